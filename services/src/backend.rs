//! Choosing the backend at run time: `--device cpu` runs on burn-flex (the CPU backend chosen
//! by measurement, `docs/BENCHMARKS.md`), `--device cuda[:N]` on burn-cuda when the binary was
//! built with `--features cuda`.

use std::fmt;
use std::str::FromStr;

use burn::backend::{Autodiff, Flex};
use burn::tensor::backend::{AutodiffBackend, Backend};
use model::layers::{AttentionMode, Compute, ConvMode, Kernels, NormMode};

/// The CPU backend.
pub type Cpu = Flex;

#[cfg(feature = "cuda")]
pub type Gpu = burn::backend::Cuda;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("unknown device `{s}`; expected cpu, cuda or cuda:N")),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Work that runs on any inference backend.
pub trait OnBackend {
    type Output;
    fn run<B: Backend>(self, device: B::Device) -> Self::Output;
}

/// Work that runs on any training (autodiff) backend.
pub trait OnAutodiff {
    type Output;
    fn run<B: AutodiffBackend>(self, device: B::Device) -> Self::Output;
}

/// Work that trains on several devices of one backend (data parallelism).
pub trait OnAutodiffDevices {
    type Output;
    fn run<B: AutodiffBackend>(self, devices: Vec<B::Device>) -> Self::Output;
}

#[derive(Debug, thiserror::Error)]
#[error("device `{0}` needs a build with `--features cuda`; this `mmsim` was built for the CPU only")]
pub struct NoCuda(pub DeviceSpec);

/// What burn's autodiff keeps for the backward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Checkpointing {
    /// Every intermediate result the backward pass needs.
    #[default]
    None,
    /// burn's balanced checkpointing: the results of memory-bound operations (element-wise
    /// ops, normalisation, softmax) are recomputed in the backward pass instead of kept.
    Balanced,
}

/// Training on a device.
#[derive(Debug, thiserror::Error)]
pub enum AutodiffError {
    #[error(transparent)]
    NoCuda(#[from] NoCuda),
    #[error(
        "`--checkpointing balanced` is built for CUDA devices only (the CPU trains the small presets, and a second autodiff backend would double the CPU build of the training code)"
    )]
    CheckpointingOnCpu,
}

/// burn-cuda compiles each kernel through NVRTC on first use, and autotune compiles every
/// candidate of each new problem: the `paper` model needs about 700 kernels, some 20 minutes of
/// compilation. CubeCL keeps autotune results on disk but compiled kernels only when told to:
/// unless a `cubecl.toml` says otherwise, mmsim keeps them in `$XDG_CACHE_HOME/mmsim/kernels`
/// (or `~/.cache/mmsim/kernels`), so that the cost is paid once per machine.
#[cfg(feature = "cuda")]
fn cuda_device(n: usize) -> burn::backend::cuda::CudaDevice {
    use burn::cubecl::config::{CubeClRuntimeConfig, RuntimeConfig, cache::CacheConfig};
    static CONFIGURED: std::sync::Once = std::sync::Once::new();
    CONFIGURED.call_once(|| {
        let mut config = CubeClRuntimeConfig::from_current_dir().override_from_env();
        if config.compilation.cache.is_none() {
            let base = std::env::var_os("XDG_CACHE_HOME")
                .map(std::path::PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")));
            if let Some(base) = base {
                let dir = base.join("mmsim").join("kernels");
                tracing::info!(dir = %dir.display(), "compiled GPU kernels are cached");
                config.compilation.cache = Some(CacheConfig::File(dir));
            }
        }
        CubeClRuntimeConfig::set(config);
    });
    burn::backend::cuda::CudaDevice::new(n)
}

pub fn dispatch<W: OnBackend>(spec: DeviceSpec, work: W) -> Result<W::Output, NoCuda> {
    match spec {
        DeviceSpec::Cpu => Ok(work.run::<Cpu>(Default::default())),
        #[cfg(feature = "cuda")]
        DeviceSpec::Cuda(n) => Ok(work.run::<Gpu>(cuda_device(n))),
        #[cfg(not(feature = "cuda"))]
        DeviceSpec::Cuda(_) => Err(NoCuda(spec)),
    }
}

pub fn dispatch_autodiff<W: OnAutodiff>(
    spec: DeviceSpec,
    checkpointing: Checkpointing,
    work: W,
) -> Result<W::Output, AutodiffError> {
    match (spec, checkpointing) {
        (DeviceSpec::Cpu, Checkpointing::None) => Ok(work.run::<Autodiff<Cpu>>(Default::default())),
        (DeviceSpec::Cpu, Checkpointing::Balanced) => Err(AutodiffError::CheckpointingOnCpu),
        #[cfg(feature = "cuda")]
        (DeviceSpec::Cuda(n), Checkpointing::None) => Ok(work.run::<Autodiff<Gpu>>(cuda_device(n))),
        #[cfg(feature = "cuda")]
        (DeviceSpec::Cuda(n), Checkpointing::Balanced) => Ok(work
            .run::<Autodiff<Gpu, burn::backend::autodiff::checkpoint::strategy::BalancedCheckpointing>>(
                cuda_device(n),
            )),
        #[cfg(not(feature = "cuda"))]
        (DeviceSpec::Cuda(_), _) => Err(NoCuda(spec).into()),
    }
}

/// The kernels that pay for sampling on a device (measured: `docs/BENCHMARKS.md`). On the GPU
/// the products and convolutions take f32 operands (TF32 on the tensor cores): with cuDNN's
/// convolutions a 20-step clip at batch 1 took 1,092 ms against 1,372 with bf16 operands, whose
/// casts cost more than they save there; a batch-16 step is faster with bf16 (319.5 against
/// 369.4 ms, H100, 2026-12-25), so batched sampling may pass `--compute bf16`.
pub fn fast_settings(spec: DeviceSpec) -> Kernels {
    match spec {
        DeviceSpec::Cpu => Kernels {
            conv: ConvMode::Native,
            compute: Compute::F32,
            norm: NormMode::Matmul,
            attention: AttentionMode::Module,
            split_k: 0,
            split_k_dense: 0,
        },
        // `module::attention`, which the GPU build runs as cubek's tensor-core flash kernel:
        // 2.9x burn's fallback and 2.4x the naive attention as a single op (H200, 2026-12-21).
        // Whole-row group norms with the build's `auto` reductions: a batch-1 clip 15 %, a
        // batch-16 step 6 % and a training step 10 % faster than the folded rows with burn's
        // reductions (H100, 2026-12-25). Convolutions as burn's `conv2d`, which the GPU build
        // runs through cuDNN: a batch-16 step 20 % and a batch-1 step 7-13 % faster than the
        // im2col products, at a third of the batch-16 memory (H100, 2026-12-25).
        DeviceSpec::Cuda(_) => Kernels {
            conv: ConvMode::Native,
            compute: Compute::F32,
            norm: NormMode::Rows,
            attention: AttentionMode::Module,
            split_k: 0,
            split_k_dense: 0,
        },
    }
}

/// The kernels for training. On the GPU the products keep bf16 operands, which the backward
/// pass stores at half the size of f32 ones (f32 operands were 3 % faster at 37 % more memory),
/// and the dense layers' weight gradients are split over groups of 1,024 rows (with the im2col
/// convolutions' split, the paper's batch of 18 took 5.1 s a step against 8.1 s unsplit, H200,
/// 2026-12-20). cuDNN computes the convolutions' weight gradients itself: the batch of 18 in
/// micro-batches of 9 took 1,551 ms against 2,039 with the split im2col products (H200,
/// 2026-12-25).
pub fn training_settings(spec: DeviceSpec) -> Kernels {
    match spec {
        DeviceSpec::Cpu => fast_settings(spec),
        DeviceSpec::Cuda(_) => Kernels { compute: Compute::Bf16, split_k_dense: 1024, ..fast_settings(spec) },
    }
}

/// [`dispatch_autodiff`] for several devices, which must all be CPUs or all be CUDA devices.
pub fn dispatch_autodiff_devices<W: OnAutodiffDevices>(
    specs: &[DeviceSpec],
    work: W,
) -> anyhow::Result<W::Output> {
    let cuda: Vec<usize> =
        specs.iter().filter_map(|s| if let DeviceSpec::Cuda(n) = s { Some(*n) } else { None }).collect();
    match (cuda.len(), specs.len()) {
        (_, 0) => anyhow::bail!("no device given"),
        (0, n) => Ok(work.run::<Autodiff<Cpu>>(vec![Default::default(); n])),
        #[cfg(feature = "cuda")]
        (c, n) if c == n => {
            let mut seen = cuda.clone();
            seen.sort_unstable();
            seen.dedup();
            anyhow::ensure!(seen.len() == n, "the devices {specs:?} name one GPU twice");
            Ok(work.run::<Autodiff<Gpu>>(cuda.into_iter().map(cuda_device).collect()))
        }
        #[cfg(not(feature = "cuda"))]
        (c, n) if c == n => Err(NoCuda(specs[0]).into()),
        _ => anyhow::bail!(
            "the devices {specs:?} mix the CPU and CUDA; data parallelism needs devices of one backend"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reports that it ran.
    struct Ran;

    impl OnAutodiff for Ran {
        type Output = &'static str;
        fn run<B: AutodiffBackend>(self, _: B::Device) -> Self::Output {
            "ran"
        }
    }

    #[test]
    fn balanced_checkpointing_on_the_cpu_is_refused_with_its_reason() {
        assert_eq!(dispatch_autodiff(DeviceSpec::Cpu, Checkpointing::None, Ran).unwrap(), "ran");
        let err = dispatch_autodiff(DeviceSpec::Cpu, Checkpointing::Balanced, Ran).unwrap_err();
        assert!(err.to_string().contains("CUDA devices only"), "{err}");
    }
}
