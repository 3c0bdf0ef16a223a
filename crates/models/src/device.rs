//! Where the models run (`models.device`, `--device`): one choice, resolved once when the models
//! are loaded, so that no model picks a device of its own.

use crate::error::{Error, ErrorCode, Result};
pub use candle_core::Device;

/// `auto` (the first GPU when this binary has CUDA and the machine one, else the CPU), `cpu`,
/// `cuda` (GPU 0) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceChoice {
    #[default]
    Auto,
    Cpu,
    Cuda(usize),
}

/// Whether this binary was built with the `cuda` feature.
pub const HAS_CUDA: bool = cfg!(feature = "cuda");

impl std::str::FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" | "gpu" => Ok(DeviceChoice::Cuda(0)),
            _ => t
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceChoice::Cuda)
                .ok_or_else(|| format!("device {s:?}: expected auto, cpu, cuda or cuda:N")),
        }
    }
}

impl std::fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceChoice::Auto => f.write_str("auto"),
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl TryFrom<String> for DeviceChoice {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

impl From<DeviceChoice> for String {
    fn from(d: DeviceChoice) -> String {
        d.to_string()
    }
}

impl DeviceChoice {
    /// The device itself. Asking for a GPU that this binary cannot drive, or that the machine
    /// lacks, is an error that says which (never a silent fall-back to the CPU).
    pub fn open(self) -> Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Auto if !HAS_CUDA => Ok(Device::Cpu),
            DeviceChoice::Auto => Ok(Device::new_cuda(0).unwrap_or(Device::Cpu)),
            DeviceChoice::Cuda(_) if !HAS_CUDA => Err(Error::new(
                ErrorCode::InvalidArgument,
                format!(
                    "device {self}: this gpcr was built without CUDA: build it with `--features cuda` \
                     (tools/cuda/build.sh does without a toolkit), or use device cpu"
                ),
            )
            .with("field", "device")
            .with("value", self.to_string())),
            DeviceChoice::Cuda(n) => Device::new_cuda(n).map_err(|e| {
                Error::new(ErrorCode::ModelUnavailable, format!("device {self}: no usable CUDA GPU {n}: {e}"))
                    .with("field", "device")
                    .with("value", self.to_string())
            }),
        }
    }
}

/// Whether `dtype` can run on `device`: candle has no bf16 matrix product on the CPU, so bf16
/// there is refused up front (f16 runs, slowly; f32 is the CPU's fastest).
pub fn check_precision(device: &Device, dtype: candle_core::DType) -> Result<()> {
    if device.is_cpu() && dtype == candle_core::DType::BF16 {
        return Err(Error::invalid_argument(
            "dtype",
            "bf16",
            "candle has no bf16 matrix product on the CPU: use f32 (the fastest on CPUs) or f16",
        ));
    }
    Ok(())
}

/// A GPU run's intermediate must be on its device: a tensor that landed on the CPU in the middle
/// is a silent fall-back (slow, and a bug), reported as an internal error naming `what`.
pub fn ensure_on(t: &candle_core::Tensor, device: &Device, what: &str) -> Result<()> {
    if t.device().same_device(device) {
        return Ok(());
    }
    Err(Error::internal(format!(
        "{what} was computed on {} instead of {}: a fall-back off the models' device",
        device_name(t.device()),
        device_name(device)
    )))
}

/// How a device is reported (`/v1/models`, logs): `cpu` or `cuda:N`.
pub fn device_name(d: &Device) -> String {
    match d.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// A device's name and memory, as `/readyz` and `/v1/models` show them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct DeviceMemory {
    /// `NVIDIA H100 80GB HBM3`, or the CPU's model name.
    pub name: String,
    pub total_bytes: u64,
    /// Free on the GPU (the driver's count, other processes included); available on the host.
    pub free_bytes: u64,
}

/// What the device has and has free now (`None` where that cannot be read).
pub fn memory(d: &Device) -> Option<DeviceMemory> {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(c) = d {
        let ctx = c.cuda_stream().context().clone();
        let (free, total) = ctx.mem_get_info().ok()?;
        let name = ctx.name().unwrap_or_else(|_| device_name(d));
        return Some(DeviceMemory { name, total_bytes: total as u64, free_bytes: free as u64 });
    }
    if d.is_cpu() {
        return host_memory();
    }
    None
}

/// The most GPU memory taken while a watch ran: a thread polls the driver's free count every
/// millisecond, so the peak includes every allocation this process (or another on the same GPU)
/// made, candle's caching allocator included. GPU only; a CPU has no such count.
pub struct MemoryWatch {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<u64>,
    /// Free bytes when the watch started.
    pub free_at_start: u64,
}

impl MemoryWatch {
    pub fn start(device: &Device) -> Option<MemoryWatch> {
        if device.is_cpu() {
            return None;
        }
        let free_at_start = memory(device)?.free_bytes;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (d, flag) = (device.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut least = free_at_start;
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(m) = memory(&d) {
                    least = least.min(m.free_bytes);
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            least
        });
        Some(MemoryWatch { stop, thread, free_at_start })
    }

    /// The least free memory seen, in bytes.
    pub fn least_free(self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.join().unwrap_or(self.free_at_start)
    }

    /// Stop watching: the most memory taken above what was free at the start, in bytes.
    pub fn peak_used(self) -> u64 {
        let start = self.free_at_start;
        start - self.least_free().min(start)
    }
}

/// The host's memory (Linux /proc; `None` elsewhere).
fn host_memory() -> Option<DeviceMemory> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib = |key: &str| -> Option<u64> {
        let line = info.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|k| k * 1024)
    };
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let name = cpu
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map_or("cpu".to_string(), |(_, v)| v.trim().to_string());
    Some(DeviceMemory { name, total_bytes: kib("MemTotal:")?, free_bytes: kib("MemAvailable:")? })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_print_and_open_or_say_why_not() {
        for (text, want) in [
            ("auto", DeviceChoice::Auto),
            ("CPU", DeviceChoice::Cpu),
            ("cuda", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(text.parse::<DeviceChoice>().unwrap(), want);
            assert_eq!(want.to_string().parse::<DeviceChoice>().unwrap(), want);
        }
        let e = "tpu".parse::<DeviceChoice>().unwrap_err();
        assert!(e.contains("\"tpu\"") && e.contains("cuda:N"), "{e}");
        assert!("cuda:x".parse::<DeviceChoice>().is_err());
        assert_eq!(device_name(&DeviceChoice::Cpu.open().unwrap()), "cpu");
        let m = memory(&Device::Cpu).expect("this Linux host's memory");
        assert!(m.total_bytes > 1 << 30 && m.free_bytes <= m.total_bytes && !m.name.is_empty(), "{m:?}");
        if !HAS_CUDA {
            assert!(DeviceChoice::Auto.open().unwrap().is_cpu(), "auto is the CPU without CUDA");
            let e = DeviceChoice::Cuda(0).open().unwrap_err();
            assert_eq!(e.code, ErrorCode::InvalidArgument);
            assert!(
                e.message.contains("built without CUDA") && e.message.contains("--features cuda"),
                "{e:?}"
            );
        }
    }
}
