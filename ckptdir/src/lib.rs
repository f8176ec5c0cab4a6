//! Atomic checkpoint directories, shared by every component that
//! checkpoints (learner, replay).
//!
//! A checkpoint is a directory `ckpt-N` (N zero-padded) holding the caller's
//! files and a `DONE` marker. It is written under a temporary name, completed
//! with `DONE`, then renamed, so a crash leaves either the previous
//! checkpoint or a complete new one; [`list`] returns only directories with
//! `DONE`.

use std::path::{Path, PathBuf};

/// An I/O error with the path it happened on.
#[derive(Debug)]
pub struct Error {
    pub path: PathBuf,
    pub source: std::io::Error,
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.source)
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

fn at(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `files` (name, bytes) and `DONE` (holding `number`) as checkpoint
/// `ckpt-{number:0width$}` in `dir`, replacing one of the same number, then
/// removes all but the newest `keep` (at least one). Returns the directory.
///
/// Every file and the directory are fsynced before the rename and the parent
/// after it, so a checkpoint that [`list`] shows survives a power loss. On an
/// error (a full disk, say) the temporary directory is removed before
/// returning; temporary directories left by processes that died while
/// writing are removed too. Blocking.
pub fn write(
    dir: &Path,
    number: u64,
    width: usize,
    files: &[(&str, &[u8])],
    keep: usize,
) -> Result<PathBuf, Error> {
    std::fs::create_dir_all(dir).map_err(at(dir))?;
    remove_stale_temporaries(dir)?;
    let name = format!("ckpt-{number:0width$}");
    let tmp = dir.join(format!("{TMP_PREFIX}{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(at(&tmp))?;
    }
    let written = write_all(&tmp, number, files);
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let fin = dir.join(&name);
    if fin.exists() {
        std::fs::remove_dir_all(&fin).map_err(at(&fin))?;
    }
    std::fs::rename(&tmp, &fin).map_err(at(&fin))?;
    sync_dir(dir)?;
    for (_, old) in list(dir)?.iter().rev().skip(keep.max(1)) {
        std::fs::remove_dir_all(old).map_err(at(old))?;
    }
    Ok(fin)
}

/// Temporary checkpoint directories are `{TMP_PREFIX}ckpt-N-PID`.
const TMP_PREFIX: &str = ".tmp-";

/// Writes and fsyncs the files and `DONE` in a new directory `tmp`.
fn write_all(tmp: &Path, number: u64, files: &[(&str, &[u8])]) -> Result<(), Error> {
    use std::io::Write;
    std::fs::create_dir(tmp).map_err(at(tmp))?;
    let done = number.to_string();
    for (file, bytes) in files.iter().copied().chain([("DONE", done.as_bytes())]) {
        let path = tmp.join(file);
        let mut f = std::fs::File::create(&path).map_err(at(&path))?;
        f.write_all(bytes).map_err(at(&path))?;
        f.sync_all().map_err(at(&path))?;
    }
    sync_dir(tmp)
}

fn sync_dir(dir: &Path) -> Result<(), Error> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(at(dir))
}

/// Removes `{TMP_PREFIX}*-PID` directories in `dir` whose process is gone
/// (or is this one: a previous attempt of ours that failed).
fn remove_stale_temporaries(dir: &Path) -> Result<(), Error> {
    let rd = std::fs::read_dir(dir).map_err(at(dir))?;
    for entry in rd.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(TMP_PREFIX) else {
            continue;
        };
        let pid = rest
            .rsplit_once('-')
            .and_then(|(_, p)| p.parse::<u32>().ok());
        let alive = pid
            .is_some_and(|p| p != std::process::id() && Path::new(&format!("/proc/{p}")).exists());
        if !alive {
            let path = entry.path();
            std::fs::remove_dir_all(&path).map_err(at(&path))?;
        }
    }
    Ok(())
}

/// The number after the newest complete checkpoint in `dir` (1 when there is
/// none): a counter that only grows, whatever the caller's own counters do.
pub fn next_number(dir: &Path) -> Result<u64, Error> {
    Ok(list(dir)?.last().map_or(1, |(n, _)| n + 1))
}

/// Complete checkpoints (`ckpt-N` with `DONE`) in `dir`, oldest first, with
/// their numbers; empty when `dir` does not exist.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, Error> {
    let mut out = Vec::new();
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(at(dir)(e)),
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

/// Whether `path` is a complete checkpoint (has `DONE`).
pub fn is_complete(path: &Path) -> bool {
    path.join("DONE").is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_list_prune_and_partial_directories() {
        let d = tempfile::tempdir().unwrap();
        for n in [3u64, 1, 2] {
            write(d.path(), n, 4, &[("a.bin", &[n as u8])], 2).unwrap();
        }
        let got: Vec<u64> = list(d.path()).unwrap().iter().map(|(n, _)| *n).collect();
        assert_eq!(got, vec![2, 3]);
        assert_eq!(
            std::fs::read(d.path().join("ckpt-0003/a.bin")).unwrap(),
            vec![3]
        );
        std::fs::create_dir(d.path().join("ckpt-0009")).unwrap();
        assert_eq!(list(d.path()).unwrap().len(), 2);
        assert!(!is_complete(&d.path().join("ckpt-0009")));
        assert!(list(&d.path().join("missing")).unwrap().is_empty());
        assert_eq!(next_number(d.path()).unwrap(), 4);
        assert_eq!(next_number(&d.path().join("missing")).unwrap(), 1);
    }

    #[test]
    fn temporaries_of_dead_writers_and_failed_writes_are_removed() {
        let d = tempfile::tempdir().unwrap();
        // Left by a writer that was SIGKILLed (no such process) and by one
        // that is still writing (this test's parent process is alive).
        let dead = d.path().join(".tmp-ckpt-0007-4294967");
        std::fs::create_dir(&dead).unwrap();
        std::fs::write(dead.join("a.bin"), [0u8; 1000]).unwrap();
        let parent = std::os::unix::process::parent_id();
        let live = d.path().join(format!(".tmp-ckpt-0008-{parent}"));
        std::fs::create_dir(&live).unwrap();
        write(d.path(), 1, 4, &[("a.bin", &[1])], 2).unwrap();
        assert!(!dead.exists(), "a dead writer's temporary is removed");
        assert!(live.exists(), "a live writer's temporary is kept");
        // A write that fails (a file name that cannot be created) leaves no
        // temporary and no checkpoint behind.
        let e = write(d.path(), 2, 4, &[("no/such/dir", &[2])], 2).unwrap_err();
        assert!(e.to_string().contains("no/such/dir"), "{e}");
        let left: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(".tmp-") && !n.ends_with(&parent.to_string()))
            .collect();
        assert!(left.is_empty(), "{left:?}");
        assert_eq!(list(d.path()).unwrap().len(), 1);
    }
}
