//! Replay checkpoints: a directory `ckpt-NNNNNNNNNNNN` (a counter that only
//! grows, twelve digits; a `Reset` does not turn it back) holding `table.bin`
//! (a [`Table::snapshot`]: data, priorities, rate-limiter counters),
//! `meta.json` (the table's statistics) and a `DONE` marker. Written under a
//! temporary name, fsynced, completed with `DONE`, then renamed (see
//! [`ckptdir::write`]); [`restore_latest`] loads the newest directory with
//! `DONE` that loads, skipping partial ones.

use std::path::{Path, PathBuf};

use crate::error::{ReplayError, Result};
use crate::table::{Table, TableConfig, KEY_INCARNATION_SHIFT};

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

/// The file in a checkpoint directory that records the last key incarnation taken.
pub const INCARNATION_FILE: &str = "incarnation";

fn read_incarnation(dir: &Path) -> Result<Option<u64>> {
    let path = dir.join(INCARNATION_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => text
            .trim()
            .parse()
            .map(Some)
            .map_err(|e| ReplayError::Checkpoint {
                path,
                msg: format!("not a key incarnation ({e}): {text:?}"),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&path, e)),
    }
}

/// Records `incarnation` in `dir` durably (a temporary file, fsynced, renamed, the directory fsynced).
fn write_incarnation(dir: &Path, incarnation: u64) -> Result<()> {
    use std::io::Write;
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let path = dir.join(INCARNATION_FILE);
    let tmp = dir.join(format!(".{INCARNATION_FILE}.tmp"));
    let mut f = std::fs::File::create(&tmp).map_err(|e| io(&tmp, e))?;
    writeln!(f, "{incarnation}").map_err(|e| io(&tmp, e))?;
    f.sync_all().map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io(dir, e))
}

/// The largest key incarnation (the key bits above [`KEY_INCARNATION_SHIFT`]).
pub const MAX_INCARNATION: u64 = (1 << (64 - KEY_INCARNATION_SHIFT)) - 1;

/// The incarnation after every one recorded in `dir`, at least `at_least`,
/// recorded before it is returned.
fn reserve(dir: &Path, at_least: u64) -> Result<u64> {
    let n = match read_incarnation(dir)? {
        Some(last) => last.saturating_add(1).max(at_least),
        None => at_least,
    };
    if n > MAX_INCARNATION {
        return Err(ReplayError::Checkpoint {
            path: dir.join(INCARNATION_FILE),
            msg: format!(
                "key incarnation {n} is past the last one ({MAX_INCARNATION}): keys would repeat; \
                 start a fresh checkpoint directory"
            ),
        });
    }
    write_incarnation(dir, n)?;
    Ok(n)
}

/// Moves `table` to a key incarnation that no table serving from `dir`
/// took before, and records it there, so that its keys are never ones an
/// earlier process issued. Call before the table issues a key. Blocking
/// (writes and fsyncs a small file). Returns the incarnation.
pub fn claim_incarnation(dir: &Path, table: &Table) -> Result<u64> {
    let n = reserve(dir, table.incarnation())?;
    table.advance_to_incarnation(n);
    Ok(n)
}

/// What a service serves from `dir`: the newest checkpoint that loads (see
/// [`restore_latest`]) or an empty table, on a freshly claimed key
/// incarnation ([`claim_incarnation`]). Returns the checkpoint restored.
pub fn open(dir: &Path, cfg: TableConfig) -> Result<(Option<PathBuf>, Table)> {
    let (path, table) = match restore_latest(dir, cfg)? {
        Some((p, t)) => (Some(p), t),
        None => (None, Table::new(cfg)?),
    };
    claim_incarnation(dir, &table)?;
    Ok((path, table))
}

/// [`Table::reset`] for a table serving from `dir`: the new incarnation is
/// recorded before the reset, so that no later process reuses it.
pub fn reset(dir: &Path, table: &Table) -> Result<()> {
    let n = reserve(dir, table.incarnation() + 1)?;
    table.reset_into(n);
    Ok(())
}
