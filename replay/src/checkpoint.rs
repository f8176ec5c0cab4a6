//! Replay checkpoints: a directory `ckpt-NNNNNNNNNNNN` (a counter that only
//! grows, twelve digits; a `Reset` does not turn it back) holding `table.bin`
//! (a [`Table::snapshot`]: data, priorities, rate-limiter counters),
//! `meta.json` (the table's statistics) and a `DONE` marker. Written under a
//! temporary name, fsynced, completed with `DONE`, then renamed (see
//! [`ckptdir::write`]); [`restore_latest`] loads the newest directory with
//! `DONE` that loads, skipping partial ones.

use std::path::{Path, PathBuf};

use crate::error::{ReplayError, Result};
use crate::table::{Table, TableConfig};

fn io(path: &Path, e: std::io::Error) -> ReplayError {
    ReplayError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// Writes a checkpoint of `table` into `dir`, keeping the newest `keep`.
/// Returns the checkpoint directory.
pub fn save(table: &Table, dir: &Path, keep: usize) -> Result<PathBuf> {
    let snapshot = table.snapshot();
    let info = table.info();
    let meta = serde_json::to_vec_pretty(&info).expect("json");
    let files: [(&str, &[u8]); 2] = [("table.bin", &snapshot), ("meta.json", &meta)];
    let number = ckptdir::next_number(dir).map_err(|e| io(&e.path, e.source))?;
    ckptdir::write(dir, number, 12, &files, keep).map_err(|e| io(&e.path, e.source))
}

/// Complete checkpoints in `dir`, oldest first.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    ckptdir::list(dir).map_err(|e| io(&e.path, e.source))
}

/// Loads one checkpoint directory into a table with configuration `cfg`.
pub fn load(path: &Path, cfg: TableConfig) -> Result<Table> {
    let ck = |m: String| ReplayError::Checkpoint {
        path: path.to_path_buf(),
        msg: m,
    };
    if !ckptdir::is_complete(path) {
        return Err(ck("incomplete (no DONE marker)".into()));
    }
    let bytes =
        std::fs::read(path.join("table.bin")).map_err(|e| io(&path.join("table.bin"), e))?;
    Table::from_snapshot(cfg, &bytes).map_err(|e| ck(e.to_string()))
}

/// The newest complete checkpoint in `dir` that loads, as a table, or
/// `None` when there is none. A newer one that fails to load (corrupt,
/// truncated) is skipped with a warning naming it and why, and left on disk
/// for inspection; when every checkpoint fails, the newest one's error is
/// returned rather than an empty table.
pub fn restore_latest(dir: &Path, cfg: TableConfig) -> Result<Option<(PathBuf, Table)>> {
    let all = list(dir)?;
    let mut newest_error = None;
    for (_, p) in all.into_iter().rev() {
        match load(&p, cfg) {
            Ok(t) => return Ok(Some((p, t))),
            Err(e) => {
                tracing::warn!(path = %p.display(), error = %e, "skipping a replay checkpoint that does not load; trying an older one");
                newest_error.get_or_insert(e);
            }
        }
    }
    match newest_error {
        Some(e) => Err(e),
        None => Ok(None),
    }
}
