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

fn at(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `files` (name, bytes) and `DONE` (holding `number`) as checkpoint
/// `ckpt-{number:0width$}` in `dir`, replacing one of the same number, then
/// removes all but the newest `keep` (at least one). Returns the directory.
pub fn write(
    dir: &Path,
    number: u64,
    width: usize,
    files: &[(&str, &[u8])],
    keep: usize,
) -> Result<PathBuf, Error> {
    std::fs::create_dir_all(dir).map_err(at(dir))?;
    let name = format!("ckpt-{number:0width$}");
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(at(&tmp))?;
    }
    std::fs::create_dir(&tmp).map_err(at(&tmp))?;
    for (file, bytes) in files {
        let path = tmp.join(file);
        std::fs::write(&path, bytes).map_err(at(&path))?;
    }
    let done = tmp.join("DONE");
    std::fs::write(&done, number.to_string()).map_err(at(&done))?;
    let fin = dir.join(&name);
    if fin.exists() {
        std::fs::remove_dir_all(&fin).map_err(at(&fin))?;
    }
    std::fs::rename(&tmp, &fin).map_err(at(&fin))?;
    for (_, old) in list(dir)?.iter().rev().skip(keep.max(1)) {
        std::fs::remove_dir_all(old).map_err(at(old))?;
    }
    Ok(fin)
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
    }
}
