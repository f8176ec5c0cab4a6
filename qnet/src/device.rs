//! Choosing the compute device.
//!
//! The CUDA half of libtorch (`libtorch_cuda.so`) is not linked into the
//! binaries: on a machine without the CUDA libraries it cannot be loaded, and
//! a linked-in library that fails to load stops a program before `main`.
//! [`init`] loads it at run time instead when it can, which registers the CUDA
//! backend with libtorch, so the same binary uses a GPU where there is one and
//! the CPU elsewhere.

use std::sync::OnceLock;

use tch::Device;

static CUDA_LOADED: OnceLock<bool> = OnceLock::new();

/// Tries once to load libtorch's CUDA library (from the libtorch the binary
/// was built against, then from the loader's search path). Returns whether it
/// is loaded. Thread-safe; later calls return the first answer.
pub fn init() -> bool {
    *CUDA_LOADED.get_or_init(|| {
        let mut candidates = vec![];
        if let Some(dir) = option_env!("SAFEPICKING_LIBTORCH_LIB") {
            candidates.push(format!("{dir}/libtorch_cuda.so"));
        }
        candidates.push("libtorch_cuda.so".to_string());
        candidates.into_iter().any(|path| {
            let Ok(c) = std::ffi::CString::new(path) else {
                return false;
            };
            // SAFETY: dlopen with a valid NUL-terminated path; the handle is
            // deliberately kept open for the life of the process.
            let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
            !handle.is_null()
        })
    })
}

/// The best device: the first CUDA device when CUDA is usable, else the CPU.
pub fn best() -> Device {
    init();
    Device::cuda_if_available()
}

/// Parses `cpu`, `cuda`, `cuda:N` or `auto`.
pub fn parse(s: &str) -> crate::Result<Device> {
    match s {
        "auto" => Ok(best()),
        "cpu" => Ok(Device::Cpu),
        "cuda" => {
            init();
            if tch::Cuda::is_available() {
                Ok(Device::Cuda(0))
            } else {
                Err(crate::QnetError::Config(
                    "device `cuda` requested but CUDA is not available".into(),
                ))
            }
        }
        _ => match s
            .strip_prefix("cuda:")
            .and_then(|n| n.parse::<usize>().ok())
        {
            Some(n) => {
                init();
                if (n as i64) < tch::Cuda::device_count() {
                    Ok(Device::Cuda(n))
                } else {
                    Err(crate::QnetError::Config(format!(
                        "device {s} is not available"
                    )))
                }
            }
            None => Err(crate::QnetError::Config(format!(
                "unknown device {s:?}: expected auto, cpu, cuda or cuda:N"
            ))),
        },
    }
}
