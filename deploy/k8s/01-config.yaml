# The experiment config: config/train.toml verbatim (the test suite checks
# that they are equal). The pods override the transport (grpc across hosts),
# the run directory and the listen addresses through environment variables.
apiVersion: v1
kind: ConfigMap
metadata:
  name: safepicking-experiment
  namespace: safepicking
data:
  experiment.toml: |
    # `safepicking train --config config/train.toml` (every field is optional;
    # the values below are the defaults, DESIGN.md section 2). Command-line flags
    # or environment variables override some fields: --actors / SAFEPICKING_ACTORS,
    # --iterations / SAFEPICKING_ITERATIONS, --run-dir / SAFEPICKING_RUN_DIR,
    # --transport / SAFEPICKING_TRANSPORT, --device / SAFEPICKING_DEVICE
    # (--config / SAFEPICKING_CONFIG names this file). The same file drives
    # `safepicking learner` and `safepicking actor` run as separate processes.

    run_dir = "runs/default"        # config.toml, checkpoints/, replay/, metrics.csv
    actors = 1                      # actor processes (each runs actor.envs environments)
    transport = "shm"               # "shm" (iceoryx2, same host) or "grpc"
    replay_process = false          # true: the replay service as its own process, restarted from its checkpoint if it dies
    params_listen = "127.0.0.1:50070"  # the learner's parameter source
    metrics_every_s = 5.0           # seconds between metrics.csv rows
    metrics_listen = "127.0.0.1:9100"  # learner metrics (safepicking_learner_*, safepicking_fleet_*)
    actor_metrics_listen = "127.0.0.1:0"  # each actor's (safepicking_actor_*); port 0 = any, printed

    # The replay service (all of config/replay.toml; checkpoint_dir defaults to
    # RUN_DIR/replay).
    [replay]
    listen = "127.0.0.1:50051"
    metrics_listen = "127.0.0.1:9101"

    [replay.table]
    capacity = 50000
    sample_batch = 128              # must equal learner.batch
    num_actions = 729               # the action set's size
    num_classes = 7

    [replay.table.limiter]
    samples_per_insert = 16.0       # the replay ratio
    min_size_to_sample = 1000       # the learner waits for this many transitions
    error_buffer = 1024.0

    # Cost per update at batch 128 on a 2-core CPU (`safepicking bench learner`,
    # BENCHMARKS.md "Learner"): on an Intel Xeon with AVX-512 and AMX, fusion
    # 0.38-0.40 s (0.28-0.29 s with target_precision = "bf16"), pose 0.27 s,
    # fusion-lite 0.14 s, conv 0.12 s (2026-12-18, feature-major kernels and the
    # direct fused encoder); on an AMD EPYC with AVX2 only (2026-12-17),
    # fusion 0.85-0.96 s, pose 0.68 s, fusion-lite 0.22-0.25 s, conv 0.18-0.20 s;
    # about a quarter of that at batch 32. In training with one actor on the same
    # cores, fusion at batch 128 ran 1.94-2.24 updates/s on the Xeon once the
    # replay was at its ratio (the actor sets the pace): 12 000 iterations took
    # 2 h 17 min with benchmarks beside it; on the EPYC 0.93 updates/s (3.6 h).
    # The defaults are the reference's (fusion, batch 128). For a first run on
    # such a machine, fusion-lite or conv at batch 32 learn in minutes.
    [learner]
    model = "fusion"                # fusion, fusion-lite, conv, pose
    action_set = "paper"            # "paper" (729) or "reference" (972)
    num_classes = 7
    dropout = 0.1
    batch = 128
    publish_every = 100             # parameters to the actors every this many iterations
    checkpoint_every = 1000
    keep_checkpoints = 3
    iterations = 0                  # 0: until Ctrl-C
    sample_timeout_s = 10.0
    device = "cpu"                  # cpu, cuda, cuda:N, auto
    seed = 0                        # network initialisation (a fresh run)
    target_precision = "fp32"       # target max: "fp32" or "bf16" (AMX CPUs only; agreement with fp32 logged every publish_every)

    [learner.dqn]
    gamma = 0.9
    max_chunk = 9                   # motions per pass of the target max (libtorch path only: GPU or SAFEPICKING_SCORING=libtorch)

    [learner.dqn.adam]
    lr = 0.001

    [learner.dqn.target]
    mode = "soft"                   # or mode = "hard" with every = N
    tau = 0.005

    [actor]
    envs = 1                        # environments per actor process
    first_pile = 0                  # training piles first_pile .. first_pile + piles
    piles = 1000                    # (below the evaluation seeds, 9000 and up)
    pile_dir = ".cache/train-piles"
    objects = "ycb7"                # or a mesh directory such as ../shared/ycb
    max_buffered_steps = 2000       # unsent steps kept while the replay service is away
    send_batch = 8
    seed = 0

    [actor.epsilon]                 # by learner iteration
    start = 1.0
    end = 0.01
    steps = 5000

    [actor.env]                     # the environment (sim::EnvConfig)
    action_set = "paper"            # must equal learner.action_set
    episode_steps = 5               # actions per episode (N)
    joint_speed_norm = "l2"         # arm speed: 0.005 rad per physics step in the joint vector's
    #                               # Euclidean norm, as the reference's movej; "max": in the
    #                               # largest joint's (the law of the policies shipped before 2026-12-18)
    suction_stiffness = "rigid"     # the suction joint: rapier's (errors corrected within a substep);
    #                               # "contact": as soft as the contacts, as the reference's constraint
    # suction_max_force = 300.0     # a breaking suction (N); absent: the grasp holds, as
    #                               # in the reference; a drop ends the episode with -1
    # velocity_reward = 1.0         # the last step also gets minus the episode's velocity
    #                               # (the reference's --use-reward-max-velocity); 0: off

    [eval]                          # the evaluation actor: the greedy policy on piles the actors never train on
    every = 1000                    # iterations between evaluations (0: never) -> RUN/eval.csv
    piles = 50                      # seeds first_pile .. first_pile + piles
    first_pile = 8000               # validation piles (the test piles are 9000 and up)
    pile_dir = ".cache/val-piles"
