//! The libtorch runtime this build links: version, devices, and a smoke check that it computes.

use tch::{Device, Kind, Tensor};

/// Makes glibc keep freed memory for reuse instead of handing large blocks back to the kernel.
///
/// By default every allocation above a (dynamic) threshold is its own `mmap`, so each fresh
/// tensor of a few MB page-faults on first touch and is unmapped again when dropped. The planner
/// and the updates allocate thousands of such tensors per step: measured here, a Mish over
/// [5, 563, 512] took 9 ms that way and 2.7 ms with this, a batched matmul 13 ms and 7 ms. glibc's
/// threshold stops at 32 MiB, and an rgb update's convolution activations are larger (the first
/// layer's output over 6 × 256 images is 150 MB), so `mmap` is off altogether: every block comes
/// from the heap and stays there (an rgb update: about 850 ms with page faults a third of it,
/// about 550 ms without; the peak resident memory within 10 %). Called once per process, before
/// training or benchmarking; later calls do nothing.
pub fn keep_freed_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only changes allocator parameters; it is called before the heavy
        // allocations start, and glibc serialises it with allocations.
        unsafe {
            // 32 MiB is the largest threshold glibc accepts on 64-bit systems.
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_MMAP_MAX, 0);
        }
    });
}

/// Whether this CPU has AMX with bfloat16 (Sapphire Rapids and later), where bfloat16 matmuls run
/// several times faster than float32 ones.
pub fn cpu_has_amx_bf16() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
            info.lines()
                .any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_bf16"))
        })
    })
}

/// Whether bfloat16 is worth running on `device`: a GPU, a CPU with AMX-BF16, or any CPU with
/// `any_cpu` (precision experiments: bfloat16 rounds the same everywhere). Without AMX, libtorch's
/// bfloat16 matmuls are slower than float32 ones, not faster: 19× on an AVX2 AMD EPYC (a
/// [2815, 512] × [512, 512] product, one thread: 1378 ms against 73 ms).
pub fn bf16_pays_off(device: Device, any_cpu: bool) -> bool {
    device != Device::Cpu || any_cpu || cpu_has_amx_bf16()
}

/// What the linked libtorch offers.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeInfo {
    pub cuda_devices: usize,
    pub default_device: Device,
    pub cpu_threads: i32,
    /// Whether a small fp32 matmul gave the exact expected result on the default device.
    pub matmul_ok: bool,
}

/// Probes libtorch: devices, threads, and one small matmul on the default device.
pub fn probe() -> RuntimeInfo {
    let default_device = Device::cuda_if_available();
    let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]).to_device(default_device);
    let product = a.matmul(&a).to_device(Device::Cpu).to_kind(Kind::Float);
    let values: Vec<f32> = Vec::<f32>::try_from(product.reshape([-1])).unwrap_or_default();
    RuntimeInfo {
        cuda_devices: tch::Cuda::device_count() as usize,
        default_device,
        cpu_threads: tch::get_num_threads(),
        matmul_ok: values == [7.0, 10.0, 15.0, 22.0],
    }
}

/// `--threads`: libtorch's CPU threads in this process.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ThreadArgs {
    /// libtorch CPU threads [default: OMP_NUM_THREADS if set, else every core]
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=1024))]
    pub threads: Option<i32>,
}

impl ThreadArgs {
    /// Sets libtorch's thread count, when given.
    pub fn apply(&self) {
        if let Some(threads) = self.threads {
            tch::set_num_threads(threads);
        }
    }
}

/// Where tensors live (`--device`): `cuda` needs a CUDA build of libtorch and a GPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceChoice {
    #[default]
    Cpu,
    Cuda,
}

impl DeviceChoice {
    /// The libtorch device; fails when CUDA is asked for and libtorch has none.
    pub fn device(self) -> anyhow::Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda => {
                anyhow::ensure!(
                    tch::Cuda::is_available(),
                    "--device cuda: no CUDA device is available to libtorch"
                );
                Ok(Device::Cuda(0))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn libtorch_links_and_computes() {
        let info = super::probe();
        assert!(info.matmul_ok, "{info:?}");
        assert!(info.cpu_threads >= 1);
    }

    #[test]
    fn bfloat16_runs_on_gpus_on_amx_cpus_and_where_asked_only() {
        use super::{bf16_pays_off, cpu_has_amx_bf16, Device};
        assert!(bf16_pays_off(Device::Cuda(0), false));
        assert!(bf16_pays_off(Device::Cpu, true), "bf16_any_cpu forces it");
        assert_eq!(bf16_pays_off(Device::Cpu, false), cpu_has_amx_bf16());
    }
}
