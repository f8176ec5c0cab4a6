//! The run directory's CSV logs, written through `csv` with serde row types:
//! `metrics.csv` (a [`MetricsRow`] each `metrics_every_s`) and `eval.csv`
//! (an [`EvalPoint`](crate::eval::EvalPoint) per evaluation). A resumed run
//! appends to the files of the earlier launches; every row is flushed as it
//! is written, so a crash loses at most the row being written.

use std::fs::File;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use crate::{FleetError, Progress, Result};

/// One row of `metrics.csv`: the launcher's [`Progress`] at one moment.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricsRow {
    pub elapsed_s: f64,
    pub iteration: u64,
    pub version: u64,
    pub updates_per_s: f64,
    pub loss: f64,
    pub q_mean: f64,
    /// Every actor process's steps, those of ended processes and earlier
    /// launches included.
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub replay_size: usize,
    pub replay_inserts: u64,
    pub replay_ratio: f64,
    /// Means over the live actors of their last-100-episode means.
    pub mean_return: f64,
    pub mean_translation: f64,
    pub target_out_rate: f64,
    pub max_policy_lag: u64,
    /// Oldest parameter version an actor acts with (-1: one has none yet).
    pub min_actor_version: i64,
    pub actor_restarts: u64,
    /// Iteration this launch resumed from.
    pub started_at: u64,
}

impl MetricsRow {
    pub fn of(p: &Progress) -> Self {
        let a: Vec<&actor::ActorStatus> = p.actors.iter().flatten().collect();
        let mean = |f: &dyn Fn(&actor::ActorStatus) -> f64| {
            if a.is_empty() {
                0.0
            } else {
                a.iter().map(|s| f(s)).sum::<f64>() / a.len() as f64
            }
        };
        Self {
            elapsed_s: p.elapsed_s,
            iteration: p.learner.iteration,
            version: p.learner.version,
            updates_per_s: p.learner.updates_per_s,
            loss: p.learner.loss,
            q_mean: p.learner.q_mean,
            env_steps: p.env_steps(),
            env_steps_per_s: p.env_steps_per_s(),
            replay_size: p.replay_size,
            replay_inserts: p.replay_inserts,
            replay_ratio: p.replay_ratio,
            mean_return: mean(&|s| s.mean_return),
            mean_translation: mean(&|s| s.mean_translation),
            target_out_rate: mean(&|s| s.target_out_rate),
            max_policy_lag: a.iter().map(|s| s.policy_lag).max().unwrap_or(0),
            min_actor_version: a
                .iter()
                .map(|s| s.version.map_or(-1, |v| v as i64))
                .min()
                .unwrap_or(-1),
            actor_restarts: p.actor_restarts,
            started_at: p.learner.started_at,
        }
    }
}

fn csv_error(path: &Path) -> impl FnOnce(csv::Error) -> FleetError + '_ {
    move |error| FleetError::Csv {
        path: path.to_path_buf(),
        error,
    }
}

/// An append-only CSV file of `T` rows (the header is written when the file
/// is new or empty). Not thread-safe; one writer per file.
pub struct CsvLog<T> {
    path: PathBuf,
    w: csv::Writer<File>,
    _row: PhantomData<T>,
}

impl<T: serde::Serialize> CsvLog<T> {
    /// Opens `path` for appending (creating it).
    pub fn append(path: &Path) -> Result<Self> {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(crate::io(format!("opening {}", path.display())))?;
        let fresh = f
            .metadata()
            .map_err(crate::io(format!("reading {}", path.display())))?
            .len()
            == 0;
        Ok(Self {
            path: path.to_path_buf(),
            w: csv::WriterBuilder::new().has_headers(fresh).from_writer(f),
            _row: PhantomData,
        })
    }

    /// Writes and flushes one row.
    pub fn write(&mut self, row: &T) -> Result<()> {
        self.w.serialize(row).map_err(csv_error(&self.path))?;
        self.w
            .flush()
            .map_err(crate::io(format!("writing {}", self.path.display())))
    }
}

/// Every row of the CSV file at `path`.
pub fn read<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    csv::Reader::from_path(path)
        .map_err(csv_error(path))?
        .deserialize()
        .collect::<std::result::Result<_, _>>()
        .map_err(csv_error(path))
}

/// `RUN/metrics.csv`, every row.
pub fn read_metrics(run_dir: &Path) -> Result<Vec<MetricsRow>> {
    read(&run_dir.join("metrics.csv"))
}

/// `env_steps` of the last row of an existing metrics.csv (0 without one or
/// when it does not parse): a resumed run counts on from there.
pub fn last_env_steps(path: &Path) -> u64 {
    read::<MetricsRow>(path)
        .ok()
        .and_then(|rows| rows.last().map(|r| r.env_steps))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_append_across_launches_under_one_header_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        let row = |i: u64| MetricsRow {
            iteration: i,
            env_steps: 10 * i,
            min_actor_version: -1,
            loss: 0.25,
            ..MetricsRow::default()
        };
        for launch in 0..2 {
            let mut log = CsvLog::append(&path).unwrap();
            log.write(&row(2 * launch)).unwrap();
            log.write(&row(2 * launch + 1)).unwrap();
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text.matches("elapsed_s,iteration,version").count(),
            1,
            "{text}"
        );
        assert_eq!(text.lines().next().unwrap().split(',').count(), 18);
        let rows = read_metrics(dir.path()).unwrap();
        assert_eq!(rows, (0..4).map(row).collect::<Vec<_>>());
        assert_eq!(last_env_steps(&path), 30);
        assert_eq!(last_env_steps(&dir.path().join("none.csv")), 0);
    }
}
