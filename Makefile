# SafePicking-rs: the two entry points of the README, plus helpers.
#   make demo   a short training run (config/demo.toml), then evaluation piles and
#               the evaluation of the baselines, RRT-Connect, the shipped policy
#               and the one just trained (prints the table)
#   make test   formatting, lints and the whole test suite
# Every step is idempotent; nothing needs to be installed by hand on a machine
# with the Rust toolchain and Python 3 (cargo-nextest is used when present);
# `setup` fetches libtorch into .venv.

CARGO ?= cargo
BIN := target/debug/safepicking
DEMO_PILES := .cache/demo-piles
DEMO_RANGE := 9000..9100

.PHONY: all setup python-setup deploy-tools franka-sim build images demo test fmt lint unit bench clean

all: build

# libtorch 2.11.0 for tch, into .venv (once; about 1.3 GB from PyPI), and
# the plots' font (Debian's fonts-dejavu-core, when missing).
setup:
	@bash scripts/setup-libtorch.sh
	@bash scripts/setup-fonts.sh

# The Python client's virtualenv (.venv-py: grpcio, numpy) and its gRPC
# stubs generated from proto/ (once; the stubs again when a .proto changes).
python-setup:
	@bash scripts/setup-python.sh

# promtool (Debian's prometheus package) for the deploy/ tests (once).
deploy-tools:
	@bash deploy/scripts/tools.sh

# franka-sim (MuJoCo, the FCI v10 protocol of an FR3 on 127.0.0.1:1337) and
# franky-sim's FR3 model, into .venv-franka, for the robot crate's tests (once).
franka-sim:
	@bash scripts/setup-franka-sim.sh

build: setup
	$(CARGO) build --bin safepicking

# The deployment images (deploy/README.md): the locally made Debian base,
# safepicking-runtime and safepicking-prometheus. Needs Docker.
images: build deploy-tools
	bash deploy/scripts/images.sh $(BIN)

demo: build
	rm -rf runs/demo
	$(BIN) train --config config/demo.toml
	$(BIN) piles generate --first 9000 --count 100 --out $(DEMO_PILES)
	$(BIN) eval --method naive,heuristic,rrt-connect,learned --checkpoint policies/fusion-lite,runs/demo/checkpoints \
		--piles $(DEMO_RANGE) --piles-dir $(DEMO_PILES) --json .cache/demo-eval.json --png .cache/demo-eval.png

fmt:
	$(CARGO) fmt --all -- --check

lint: setup
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# One libtorch thread per test process: the runner already runs tests in
# parallel, and OpenMP threads spinning on an oversubscribed machine made the
# suite 14x slower (measured: 257 s against 18 s). The runner is nextest (one
# process per test: tests that read the process's metrics recorder rely on
# it); it is installed from crates.io when missing (once, a few minutes).
# The robot crate's FCI tests must not skip here: franka-sim is installed.
unit: setup python-setup deploy-tools franka-sim
	OMP_NUM_THREADS=1 $(CARGO) test --workspace --doc
	@$(CARGO) nextest --version >/dev/null 2>&1 || $(CARGO) install --locked cargo-nextest
	OMP_NUM_THREADS=1 SAFEPICKING_REQUIRE_FRANKA_SIM=1 $(CARGO) nextest run --workspace --no-fail-fast

test: fmt lint unit

# The simulator on both mesh sets, each with the PyBullet anchor run right
# after it (.venv-bench: pybullet from PyPI, once).
bench: build
	$(BIN) bench sim --json .cache/bench-sim-ycb7.json
	@if [ -d ../shared/ycb ]; then \
		bash scripts/setup-bench.sh && \
		$(BIN) bench sim --objects ../shared/ycb --pybullet .venv-bench/bin/python \
			--json .cache/bench-sim-meshes.json && \
		$(BIN) bench sim --objects ../shared/ycb:YcbCrackerBox,YcbMustardBottle,YcbPowerDrill,YcbMasterChefCan,YcbChipsCan,YcbGelatinBox,YcbPottedMeatCan \
			--pybullet .venv-bench/bin/python --json .cache/bench-sim-stand-ins.json; \
	fi

clean:
	$(CARGO) clean
	rm -rf .cache .venv .venv-franka
