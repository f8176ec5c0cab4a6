//! Replay checkpoints: a directory `ckpt-SSSSSSSSSSSS` (inserts so far,
//! twelve digits) holding `table.bin` (a [`Table::snapshot`]: data,
//! priorities, rate-limiter counters), `meta.json` (what and when) and a
//! `DONE` marker. Written under a temporary name, completed with `DONE`,
//! then renamed; [`restore_latest`] loads the newest directory with `DONE`
//! and skips partial ones.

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
    ckptdir::write(dir, info.inserts, 12, &files, keep).map_err(|e| io(&e.path, e.source))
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

/// The newest complete checkpoint in `dir` as a table, or `None` when there
/// is none. A newest checkpoint that fails to load is an error (it is not
/// silently skipped, since that would lose data).
pub fn restore_latest(dir: &Path, cfg: TableConfig) -> Result<Option<(PathBuf, Table)>> {
    match list(dir)?.pop() {
        None => Ok(None),
        Some((_, p)) => load(&p, cfg).map(|t| Some((p, t))),
    }
}
