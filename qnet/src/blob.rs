//! Parameter blobs: how a learner hands its network to actors and servers.
//!
//! # Format (little endian)
//! ```text
//! magic    8 bytes  "SPQNET" 0x00 0x01 (last byte: format version)
//! hlen     u32      length of the header
//! header   hlen     JSON: {"model", "action_set", "num_classes", "version",
//!                          "tensors": [{"name", "shape"}...]} (tensors sorted by name)
//! data              each tensor's float32 values in header order, row-major
//! crc32    u32      CRC-32 (IEEE) of everything before it
//! ```
//! A blob loads only into a network of the same model kind, action set,
//! class count and tensor shapes; anything else is refused with the reason.

use tch::{Device, Kind, Tensor};

use crate::error::{QnetError, Result};
use crate::{NetConfig, QNet};

const MAGIC: [u8; 8] = *b"SPQNET\x00\x01";

#[derive(serde::Serialize, serde::Deserialize)]
struct Header {
    model: String,
    action_set: String,
    num_classes: usize,
    version: u64,
    tensors: Vec<TensorInfo>,
}

#[derive(serde::Serialize, serde::Deserialize, PartialEq)]
struct TensorInfo {
    name: String,
    shape: Vec<i64>,
}

/// Serialises `net`'s parameters as parameter version `version`.
pub fn encode(net: &QNet, version: u64) -> Vec<u8> {
    let params = net.named_parameters();
    let cfg = net.config();
    let header = Header {
        model: cfg.kind.to_string(),
        action_set: cfg.action_set.to_string(),
        num_classes: cfg.num_classes,
        version,
        tensors: params
            .iter()
            .map(|(n, t)| TensorInfo {
                name: n.clone(),
                shape: t.size(),
            })
            .collect(),
    };
    let header = serde_json::to_vec(&header).expect("header serialises");
    let mut out = Vec::with_capacity(16 + header.len() + 4 * net.num_parameters() as usize);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    for (_, t) in &params {
        let v = Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))
            .expect("float tensor");
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// What a blob says about itself, without loading it.
#[derive(Clone, Debug, PartialEq)]
pub struct BlobInfo {
    pub model: String,
    pub action_set: String,
    pub num_classes: usize,
    pub version: u64,
    pub parameters: usize,
}

fn parse(bytes: &[u8]) -> Result<(Header, &[u8])> {
    let bad = |m: String| QnetError::Blob(m);
    if bytes.len() < 16 {
        return Err(bad(format!("truncated ({} bytes)", bytes.len())));
    }
    if bytes[..8] != MAGIC {
        return Err(bad(
            "not a parameter blob (bad magic or format version)".into()
        ));
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
        return Err(bad("checksum mismatch (corrupt or truncated)".into()));
    }
    let hlen = u32::from_le_bytes(body[8..12].try_into().expect("4 bytes")) as usize;
    if 12 + hlen > body.len() {
        return Err(bad("header runs past the end".into()));
    }
    let header: Header = serde_json::from_slice(&body[12..12 + hlen])
        .map_err(|e| bad(format!("bad header: {e}")))?;
    let data = &body[12 + hlen..];
    let want: usize = header
        .tensors
        .iter()
        .map(|t| t.shape.iter().product::<i64>() as usize)
        .sum();
    if data.len() != 4 * want {
        return Err(bad(format!(
            "{} data bytes for {want} parameters",
            data.len()
        )));
    }
    Ok((header, data))
}

/// Reads a blob's header (checksum verified).
pub fn info(bytes: &[u8]) -> Result<BlobInfo> {
    let (h, data) = parse(bytes)?;
    Ok(BlobInfo {
        model: h.model,
        action_set: h.action_set,
        num_classes: h.num_classes,
        version: h.version,
        parameters: data.len() / 4,
    })
}

/// The network configuration a blob was made for (dropout 0: evaluation).
pub fn config(bytes: &[u8]) -> Result<NetConfig> {
    let info = info(bytes)?;
    Ok(NetConfig {
        kind: info.model.parse()?,
        action_set: info
            .action_set
            .parse()
            .map_err(|e: sim::SimError| QnetError::Config(e.to_string()))?,
        num_classes: info.num_classes,
        dropout: 0.0,
    })
}

/// A new network on `device` holding the blob (built from its header);
/// returns it with the blob's version.
pub fn build(bytes: &[u8], device: Device) -> Result<(QNet, u64)> {
    let mut net = QNet::new(config(bytes)?, device);
    let version = load_into(&mut net, bytes)?;
    Ok((net, version))
}

/// Loads a blob into `net`, replacing its parameters, and returns the blob's
/// version. Refused (and `net` unchanged) when the blob is corrupt or was made
/// for a different network.
pub fn load_into(net: &mut QNet, bytes: &[u8]) -> Result<u64> {
    let (h, data) = parse(bytes)?;
    let cfg: &NetConfig = net.config();
    let bad = |m: String| Err(QnetError::Blob(m));
    if h.model != cfg.kind.to_string() {
        return bad(format!(
            "blob is for model {:?}, this network is {:?}",
            h.model,
            cfg.kind.name()
        ));
    }
    if h.action_set != cfg.action_set.to_string() {
        return bad(format!(
            "blob is for action set {:?}, this network uses {:?}",
            h.action_set,
            cfg.action_set.to_string()
        ));
    }
    if h.num_classes != cfg.num_classes {
        return bad(format!(
            "blob has {} object classes, this network {}",
            h.num_classes, cfg.num_classes
        ));
    }
    let params = net.named_parameters();
    let mine: Vec<TensorInfo> = params
        .iter()
        .map(|(n, t)| TensorInfo {
            name: n.clone(),
            shape: t.size(),
        })
        .collect();
    if mine != h.tensors {
        let diff = h
            .tensors
            .iter()
            .zip(&mine)
            .find(|(a, b)| a != b)
            .map(|(a, b)| format!("{} {:?} vs {} {:?}", a.name, a.shape, b.name, b.shape))
            .unwrap_or_else(|| format!("{} tensors vs {}", h.tensors.len(), mine.len()));
        return bad(format!("tensor layout differs: {diff}"));
    }
    let floats: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let device = net.device();
    let mut off = 0usize;
    tch::no_grad(|| {
        for (_, mut t) in params {
            let n = t.numel();
            let src = Tensor::from_slice(&floats[off..off + n])
                .view(t.size().as_slice())
                .to_device(device);
            t.copy_(&src);
            off += n;
        }
    });
    Ok(h.version)
}
