//! Pieces the subcommands share: the experiment config and its overrides,
//! the object set argument, pile ranges, progress bars, signal handling.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use sim::objects::{ObjectSet, ObjectSetSpec};
use sim::pile::PileConfig;

/// The experiment config and the overrides every fleet command takes (flags
/// or environment variables).
#[derive(Args, Clone)]
pub(crate) struct ExperimentArgs {
    /// Experiment config (TOML; config/train.toml documents every field).
    #[arg(long, env = "SAFEPICKING_CONFIG")]
    pub(crate) config: Option<PathBuf>,
    /// Override `learner.iterations`.
    #[arg(long, env = "SAFEPICKING_ITERATIONS")]
    pub(crate) iterations: Option<u64>,
    /// Override `run_dir`.
    #[arg(long, env = "SAFEPICKING_RUN_DIR")]
    pub(crate) run_dir: Option<PathBuf>,
    /// Override `transport` (`shm` or `grpc`).
    #[arg(long, env = "SAFEPICKING_TRANSPORT")]
    pub(crate) transport: Option<String>,
    /// Override `learner.device`.
    #[arg(long, env = "SAFEPICKING_DEVICE")]
    pub(crate) device: Option<String>,
    /// Override `learner.seed` and `actor.seed` (network initialisation and
    /// exploration): another training seed of the same config. Give it its
    /// own `--run-dir`, and run it after, not beside, another run of that
    /// config (they would share its `replay.shm.service`).
    #[arg(long, env = "SAFEPICKING_SEED")]
    pub(crate) seed: Option<u64>,
}

impl ExperimentArgs {
    /// The config file (or the defaults) with the overrides applied and resolved.
    pub(crate) fn load(&self) -> Result<fleet::TrainConfig> {
        let mut cfg = match &self.config {
            Some(p) => fleet::TrainConfig::load(p)?,
            None => fleet::TrainConfig::default(),
        };
        if let Some(i) = self.iterations {
            cfg.learner.iterations = i;
        }
        if let Some(d) = &self.run_dir {
            cfg.run_dir = d.clone();
        }
        if let Some(t) = &self.transport {
            cfg.transport = match t.as_str() {
                "shm" => fleet::Transport::Shm,
                "grpc" => fleet::Transport::Grpc,
                other => bail!("--transport {other:?}: expected shm or grpc"),
            };
        }
        if let Some(d) = &self.device {
            cfg.learner.device = d.clone();
        }
        if let Some(seed) = self.seed {
            cfg.learner.seed = seed;
            cfg.actor.seed = seed;
        }
        Ok(cfg.resolved())
    }
}

#[derive(Args)]
pub(crate) struct ObjectsArg {
    /// Object set: `ycb7` (built-in) or a directory of NAME/model.urdf (optionally `DIR:A,B,C`).
    #[arg(long, default_value = "ycb7")]
    pub(crate) objects: String,
}

impl ObjectsArg {
    pub(crate) fn load(&self) -> Result<ObjectSet> {
        let spec = ObjectSetSpec::parse(&self.objects)?;
        spec.load()
            .with_context(|| format!("loading object set {spec}"))
    }
}

/// glibc reads its tunables only when a program starts, so processes that
/// move gigabytes of observations re-execute themselves once with
/// `glibc.malloc.hugetlb=1`: malloc then asks for transparent huge pages,
/// and the kernel's clearing of fresh 4 KiB pages, which was most of the
/// replay service's time, shrinks (BENCHMARKS.md, replay section).
/// `SAFEPICKING_HUGEPAGES=0` turns this off; other tunables are kept.
pub(crate) fn reexec_with_huge_pages() {
    use std::os::unix::process::CommandExt;
    const TUNABLE: &str = "glibc.malloc.hugetlb=1";
    let current = std::env::var("GLIBC_TUNABLES").unwrap_or_default();
    if current.contains("glibc.malloc.hugetlb")
        || std::env::var("SAFEPICKING_HUGEPAGES").is_ok_and(|v| v == "0")
    {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let tunables = if current.is_empty() {
        TUNABLE.to_string()
    } else {
        format!("{current}:{TUNABLE}")
    };
    let mut args = std::env::args_os();
    let mut cmd = std::process::Command::new(exe);
    if let Some(arg0) = args.next() {
        cmd.arg0(arg0);
    }
    // `exec` returns only if it failed; then go on without huge pages.
    let err = cmd.args(args).env("GLIBC_TUNABLES", tunables).exec();
    eprintln!("note: could not re-execute with huge pages ({err}); continuing without");
}

pub(crate) fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        b = b.num_threads(n);
    }
    Ok(b.build()?)
}

pub(crate) fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta_precise}}] {{per_sec}}"
        ))
        .expect("valid template"),
    );
    pb
}

/// `START..END` (end exclusive) as a list of seeds.
pub(crate) fn parse_range(s: &str) -> Result<Vec<u64>> {
    let (a, b) = s.split_once("..").with_context(|| {
        format!("pile range {s:?}: expected START..END, for example 9000..9600")
    })?;
    let a: u64 = a
        .trim()
        .parse()
        .with_context(|| format!("pile range {s:?}: bad start"))?;
    let b: u64 = b
        .trim()
        .parse()
        .with_context(|| format!("pile range {s:?}: bad end"))?;
    if b <= a {
        bail!("pile range {s:?} is empty");
    }
    if b > sim::pile::MAX_SEED {
        bail!(
            "pile range {s:?} out of range: seeds must be below {}",
            sim::pile::MAX_SEED
        );
    }
    Ok((a..b).collect())
}

pub(crate) fn default_cache(set: &ObjectSet) -> PathBuf {
    let fp = sim::pile::pile_fingerprint(set, &PileConfig::default());
    Path::new(".cache/piles").join(format!("{fp:016x}"))
}

/// Asks the kernel for a SIGTERM when the parent process dies (even by
/// SIGKILL); an error when it is already gone.
pub(crate) fn die_with_parent_process() -> Result<()> {
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets a flag of this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
    }
    if std::os::unix::process::parent_id() == 1 {
        bail!("the launcher is gone");
    }
    Ok(())
}

pub(crate) fn read_token(path: &Option<PathBuf>) -> Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let t = t.trim().to_string();
    if t.is_empty() {
        bail!("token file {} is empty", p.display());
    }
    Ok(Some(t))
}

/// Set by SIGINT / SIGTERM once [`install_stop_handlers`] ran (the loops
/// stop cleanly).
pub(crate) static STOP: std::sync::LazyLock<std::sync::Arc<std::sync::atomic::AtomicBool>> =
    std::sync::LazyLock::new(Default::default);

/// Makes SIGINT and SIGTERM set [`STOP`].
pub(crate) fn install_stop_handlers() -> Result<()> {
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, STOP.clone())
            .with_context(|| format!("installing the handler of signal {signal}"))?;
    }
    Ok(())
}

/// `--id`: a number, or `auto` (a hash of the host name: container replicas
/// get distinct ids from one command line).
pub(crate) fn actor_id(id: &str) -> Result<u64> {
    if id != "auto" {
        return id
            .parse()
            .with_context(|| format!("--id {id:?}: expected a number or auto"));
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .context("reading the host name for --id auto")?;
    // FNV-1a, kept small so that seeds stay readable.
    let h = host.trim().bytes().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    });
    let id = h % 1_000_000;
    eprintln!("actor id {id} (from host name {:?})", host.trim());
    Ok(id)
}

/// `probe URL`: a GET of `http://host:port/path`; Ok when it answers 200
/// within 3 s (the containers' health checks).
pub(crate) fn probe(url: &str) -> Result<()> {
    let (status, body) = svc::telemetry::get(url, Duration::from_secs(3))?;
    if status != 200 {
        bail!("{url} answered {status}: {}", body.trim());
    }
    Ok(())
}

/// Binds the gRPC address `grpc` and, unless it is "", the metrics address
/// `metrics` (each error names its address).
pub(crate) async fn bind_listeners(
    grpc: &str,
    metrics: &str,
) -> Result<(tokio::net::TcpListener, Option<tokio::net::TcpListener>)> {
    let bind = |addr: &str| {
        let addr = addr.to_string();
        async move {
            tokio::net::TcpListener::bind(&addr)
                .await
                .with_context(|| format!("binding {addr}"))
        }
    };
    let g = bind(grpc).await?;
    let m = if metrics.is_empty() {
        None
    } else {
        Some(bind(metrics).await?)
    };
    Ok((g, m))
}

/// The scan options of `map` and `bench map`: which pile, how many views,
/// how many pixels.
#[derive(Args)]
pub(crate) struct ScanArgs {
    /// The pile (generated with the default procedure).
    #[arg(long, default_value_t = 9000)]
    pub(crate) seed: u64,
    /// Views of the scan trajectory.
    #[arg(long, default_value_t = 25)]
    pub(crate) views: usize,
    /// Image width in pixels (height: three quarters of it).
    #[arg(long, default_value_t = 160)]
    pub(crate) width: usize,
    /// Replace an object by its model only when its estimate leads every
    /// disagreeing hypothesis by this score (`mapping::Agreement`; 0: off).
    #[arg(long, allow_negative_numbers = true, default_value_t = mapping::Agreement::default().min_margin)]
    pub(crate) min_margin: f64,
}

impl ScanArgs {
    /// The default scan with these views, image size and replacement
    /// margin; fails on no views, an image narrower than 8 pixels or a
    /// negative margin.
    pub(crate) fn scan_config(&self) -> Result<fleet::perception::ScanConfig> {
        if self.views == 0 || self.width < 8 {
            anyhow::bail!("--views must be at least 1 and --width at least 8");
        }
        if !(self.min_margin >= 0.0 && self.min_margin.is_finite()) {
            anyhow::bail!(
                "--min-margin {} must be a finite number >= 0",
                self.min_margin
            );
        }
        let d = fleet::perception::ScanConfig::default();
        Ok(fleet::perception::ScanConfig {
            views: self.views,
            intrinsics: sim::camera::Intrinsics::d435(self.width, self.width * 3 / 4),
            agreement: mapping::Agreement {
                min_margin: self.min_margin,
                ..d.agreement
            },
            ..d
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_override_reseeds_the_learner_and_the_actors_only() {
        let args = |seed| ExperimentArgs {
            config: Some(PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/config/policy-fusion.toml"
            ))),
            iterations: None,
            run_dir: None,
            transport: None,
            device: None,
            seed,
        };
        let base = args(None).load().unwrap();
        assert_eq!((base.learner.seed, base.actor.seed), (0, 0));
        let other = args(Some(7)).load().unwrap();
        assert_eq!((other.learner.seed, other.actor.seed), (7, 7));
        assert_eq!(other.learner.iterations, base.learner.iterations);
        assert_eq!(other.run_dir, base.run_dir);
    }
}
