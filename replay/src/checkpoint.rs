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
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let name = format!("ckpt-{:012}", info.inserts);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| io(&tmp, e))?;
    let write = |f: &str, b: &[u8]| std::fs::write(tmp.join(f), b).map_err(|e| io(&tmp.join(f), e));
    write("table.bin", &snapshot)?;
    write(
        "meta.json",
        &serde_json::to_vec_pretty(&info).expect("json"),
    )?;
    write("DONE", info.inserts.to_string().as_bytes())?;
    let fin = dir.join(&name);
    if fin.exists() {
        std::fs::remove_dir_all(&fin).map_err(|e| io(&fin, e))?;
    }
    std::fs::rename(&tmp, &fin).map_err(|e| io(&fin, e))?;
    let all = list(dir)?;
    for (_, old) in all.iter().rev().skip(keep.max(1)) {
        std::fs::remove_dir_all(old).map_err(|e| io(old, e))?;
    }
    Ok(fin)
}

/// Complete checkpoints in `dir`, oldest first.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(io(dir, e)),
    };
    for entry in rd.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(n) = name
            .strip_prefix("ckpt-")
            .and_then(|s| s.parse::<u64>().ok())
        {
            if entry.path().join("DONE").is_file() {
                out.push((n, entry.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Loads one checkpoint directory into a table with configuration `cfg`.
pub fn load(path: &Path, cfg: TableConfig) -> Result<Table> {
    let ck = |m: String| ReplayError::Checkpoint {
        path: path.to_path_buf(),
        msg: m,
    };
    if !path.join("DONE").is_file() {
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
