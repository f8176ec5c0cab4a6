//! Learner checkpoints.
//!
//! A checkpoint is a directory `ckpt-IIIIIIIIII` (the iteration, ten digits)
//! holding `state.json` (format version, iteration, network and learner
//! configuration), `online.blob` and `target.blob` (parameter blobs, see
//! `qnet::blob`), `adam.bin` (optimizer moments) and a `DONE` marker. It is
//! written under a temporary name, completed with `DONE`, then renamed, so a
//! crash leaves either the previous checkpoint or a complete new one; only
//! directories with `DONE` are ever loaded.
//!
//! `adam.bin` (little endian): magic "SPADAM" 0x00 0x01, u64 step, u32 number
//! of parameters, then for each parameter (sorted by name) its first and then
//! its second moment as float32, and a CRC-32 of everything before it.

use std::path::{Path, PathBuf};

use qnet::{blob, NetConfig};
use tch::{Device, Kind, Tensor};

use crate::dqn::{Dqn, DqnConfig};
use crate::error::{LearnerError, Result};

const FORMAT_VERSION: u32 = 1;
const ADAM_MAGIC: [u8; 8] = *b"SPADAM\x00\x01";

#[derive(serde::Serialize, serde::Deserialize)]
struct State {
    format_version: u32,
    iteration: u64,
    net: NetConfig,
    dqn: DqnConfig,
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| LearnerError::io(path, e))
}

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))
        .expect("float tensor")
}

/// Writes a checkpoint of `dqn` into `dir` and keeps the newest `keep`
/// (at least one). Refuses non-finite parameters, so the last good
/// checkpoint is never replaced by a broken one. Returns the new directory.
pub fn save(dir: &Path, dqn: &Dqn, keep: usize) -> Result<PathBuf> {
    if !dqn.online.all_finite() || !dqn.target.all_finite() {
        return Err(LearnerError::NonFiniteParameters {
            iteration: dqn.iteration,
        });
    }
    let state = State {
        format_version: FORMAT_VERSION,
        iteration: dqn.iteration,
        net: *dqn.online.config(),
        dqn: dqn.cfg,
    };
    let mut adam = Vec::new();
    adam.extend_from_slice(&ADAM_MAGIC);
    adam.extend_from_slice(&dqn.adam.step.to_le_bytes());
    adam.extend_from_slice(&(dqn.adam.m.len() as u32).to_le_bytes());
    for (m, v) in dqn.adam.m.iter().zip(&dqn.adam.v) {
        for x in floats(m).into_iter().chain(floats(v)) {
            adam.extend_from_slice(&x.to_le_bytes());
        }
    }
    let crc = crc32fast::hash(&adam);
    adam.extend_from_slice(&crc.to_le_bytes());
    let files: [(&str, &[u8]); 4] = [
        (
            "state.json",
            &serde_json::to_vec_pretty(&state).expect("json"),
        ),
        ("online.blob", &blob::encode(&dqn.online, dqn.iteration)),
        ("target.blob", &blob::encode(&dqn.target, dqn.iteration)),
        ("adam.bin", &adam),
    ];
    ckptdir::write(dir, dqn.iteration, 10, &files, keep)
        .map_err(|e| LearnerError::io(e.path, e.source))
}

/// Complete checkpoints in `dir`, oldest first, with their iterations.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    ckptdir::list(dir).map_err(|e| LearnerError::io(e.path, e.source))
}

/// The newest complete checkpoint in `dir`, if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    Ok(list(dir)?.pop().map(|(_, p)| p))
}

/// Loads a checkpoint directory onto `device`: networks, optimizer state and
/// iteration exactly as saved.
pub fn load(path: &Path, device: Device) -> Result<Dqn> {
    if !ckptdir::is_complete(path) {
        return Err(LearnerError::ckpt(path, "incomplete (no DONE marker)"));
    }
    let state: State = serde_json::from_slice(&read(&path.join("state.json"))?)
        .map_err(|e| LearnerError::ckpt(path, format!("state.json: {e}")))?;
    if state.format_version != FORMAT_VERSION {
        return Err(LearnerError::ckpt(
            path,
            format!(
                "format version {} (this build reads {FORMAT_VERSION})",
                state.format_version
            ),
        ));
    }
    let mut dqn = Dqn::new(state.net, state.dqn, device)?;
    blob::load_into(&mut dqn.online, &read(&path.join("online.blob"))?)
        .map_err(|e| LearnerError::ckpt(path, format!("online.blob: {e}")))?;
    blob::load_into(&mut dqn.target, &read(&path.join("target.blob"))?)
        .map_err(|e| LearnerError::ckpt(path, format!("target.blob: {e}")))?;
    let adam = read(&path.join("adam.bin"))?;
    let bad = |m: &str| LearnerError::ckpt(path, format!("adam.bin: {m}"));
    if adam.len() < 24 || adam[..8] != ADAM_MAGIC {
        return Err(bad("not an optimizer state file"));
    }
    let (body, crc) = adam.split_at(adam.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
        return Err(bad("checksum mismatch"));
    }
    let step = u64::from_le_bytes(body[8..16].try_into().expect("8 bytes"));
    let n = u32::from_le_bytes(body[16..20].try_into().expect("4 bytes")) as usize;
    if n != dqn.adam.m.len() {
        return Err(bad("parameter count differs from the network"));
    }
    let data: Vec<f32> = body[20..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let total: usize = dqn.adam.m.iter().map(|t| 2 * t.numel()).sum();
    if data.len() != total {
        return Err(bad("size differs from the network"));
    }
    let mut off = 0;
    tch::no_grad(|| {
        for (m, v) in dqn.adam.m.iter_mut().zip(dqn.adam.v.iter_mut()) {
            for t in [m, v] {
                let k = t.numel();
                let src = Tensor::from_slice(&data[off..off + k])
                    .view(t.size().as_slice())
                    .to_device(device);
                t.copy_(&src);
                off += k;
            }
        }
    });
    dqn.adam.step = step;
    dqn.iteration = state.iteration;
    Ok(dqn)
}

/// Starts the run whose checkpoints go to `dir` from the checkpoint `from`
/// (a `ckpt-N` directory, or a directory of them such as a shipped policy's,
/// whose newest is taken): it is loaded and checked (complete, readable,
/// holding the network `net`) and written into `dir` as its first
/// checkpoint, networks, optimizer state and iteration unchanged, so the
/// learner resumes from it. Refuses a `dir` that already holds a complete
/// checkpoint, since the run would resume from that one instead, and a
/// `from` at or past `iterations` (the run's last; 0: no last), which would
/// leave nothing to train. Returns the iteration of `from`. Blocking.
pub fn start_from(
    dir: &Path,
    from: &Path,
    net: NetConfig,
    iterations: u64,
    keep: usize,
) -> Result<u64> {
    if let Some(p) = latest(dir)? {
        return Err(LearnerError::Config(format!(
            "{} already holds checkpoint {}: the run resumes from it; \
             start from {} in another run directory",
            dir.display(),
            p.display(),
            from.display()
        )));
    }
    let newest = if ckptdir::is_complete(from) {
        None
    } else {
        latest(from)?
    };
    let from = newest.as_deref().unwrap_or(from);
    let dqn = load(from, Device::Cpu)?;
    if *dqn.online.config() != net {
        return Err(LearnerError::Config(format!(
            "checkpoint {} holds another network ({:?}) than the config ({net:?})",
            from.display(),
            dqn.online.config()
        )));
    }
    if iterations != 0 && dqn.iteration >= iterations {
        return Err(LearnerError::Config(format!(
            "checkpoint {} is at iteration {}, not below the run's last ({iterations}): \
             nothing to train",
            from.display(),
            dqn.iteration
        )));
    }
    save(dir, &dqn, keep)?;
    Ok(dqn.iteration)
}
