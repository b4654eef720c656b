//! `mmsim bench`: measurements, printed as Markdown tables or JSON.

pub mod host_profile;
pub mod model;
pub mod ops;
pub mod pipeline;
#[cfg(any(feature = "host-profile", test))]
mod threads;
pub mod transport;

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Result, anyhow};
use burn::tensor::backend::Backend;

use crate::backend::{
    Checkpointing, DeviceSpec, dispatch, dispatch_autodiff, fast_settings, training_settings,
};
use crate::cli::{BenchModelArgs, BenchOpsArgs};
use crate::service::quantiles;
use ::model::layers::Kernels;
use host_profile::HostProfiler;

/// Median milliseconds of a call: wall time, and the CPU time the host spent on it.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct Timing {
    /// The call until the device has finished its work.
    pub ms: f64,
    /// The call until it returns, before waiting for the device. Near `ms`, the host did not
    /// get ahead of the device: either it was busy issuing the work the whole time or it was
    /// blocked (a full launch queue), which `host_cpu_ms` tells apart.
    pub host_ms: f64,
    /// CPU time of the calling thread over that host part: near `host_ms`, the host is busy
    /// issuing work (bound by launch overhead); well under it, the thread waited.
    #[serde(default)]
    pub host_cpu_ms: f64,
    /// CPU time of every thread of the process over the whole call (the runtime's own threads
    /// and a driver spinning while it waits for the device included).
    #[serde(default)]
    pub cpu_ms: f64,
}

/// CPU time of the calling thread or of the whole process, in milliseconds.
fn cpu_ms(clock: libc::clockid_t) -> f64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `t` is a valid timespec to write; both clocks exist on every Linux.
    let _ = unsafe { libc::clock_gettime(clock, &mut t) };
    t.tv_sec as f64 * 1e3 + t.tv_nsec as f64 / 1e6
}

/// Times `repeats` calls of `f` after a warm-up call, waiting for the device after each call;
/// what a call returns is kept until the device has finished it.
fn time<B: Backend, T>(device: &B::Device, repeats: usize, f: impl FnMut() -> T) -> Timing {
    time_profiled::<B, T>(device, repeats, None, f).expect("no profile to write")
}

/// [`time`], with the timed calls (not the warm-up) under a host profile when one is given.
fn time_profiled<B: Backend, T>(
    device: &B::Device,
    repeats: usize,
    profile: Option<(&HostProfiler, &str)>,
    mut f: impl FnMut() -> T,
) -> Result<Timing> {
    // On a GPU the first call compiles and autotunes its kernels: say how long that took.
    let t = Instant::now();
    let out = f();
    let _ = B::sync(device);
    drop(out);
    tracing::info!(seconds = t.elapsed().as_secs_f64(), "warm-up call");
    let (thread, process) = (libc::CLOCK_THREAD_CPUTIME_ID, libc::CLOCK_PROCESS_CPUTIME_ID);
    let mut timed = || -> [Vec<f64>; 4] {
        let mut samples: [Vec<f64>; 4] = Default::default();
        for _ in 0..repeats {
            let (t, thread0, process0) = (Instant::now(), cpu_ms(thread), cpu_ms(process));
            let out = f();
            let (host, host_cpu) = (t.elapsed().as_secs_f64() * 1e3, cpu_ms(thread) - thread0);
            let _ = B::sync(device);
            let (ms, cpu) = (t.elapsed().as_secs_f64() * 1e3, cpu_ms(process) - process0);
            drop(out);
            for (s, v) in samples.iter_mut().zip([ms, host, host_cpu, cpu]) {
                s.push(v);
            }
        }
        samples
    };
    let samples = match profile {
        Some((profiler, name)) => profiler.profile(name, timed)?,
        None => timed(),
    };
    let [ms, host_ms, host_cpu_ms, cpu_ms] = samples.map(|s| quantiles(s, [0.5])[0]);
    Ok(Timing { ms, host_ms, host_cpu_ms, cpu_ms })
}

pub fn run_model(args: BenchModelArgs) -> Result<ExitCode> {
    let device: DeviceSpec = args.device.parse().map_err(|e: String| anyhow!(e))?;
    let gpu = device != DeviceSpec::Cpu;
    fn parse<T: serde::de::DeserializeOwned>(s: &Option<String>, what: &str) -> Result<Option<T>> {
        s.as_ref()
            .map(|v| serde_json::from_str(&format!("\"{v}\"")).map_err(|_| anyhow!("{what}")))
            .transpose()
    }
    let conv = parse(&args.conv, "`--conv` takes native or gemm")?;
    let compute = parse(&args.compute, "`--compute` takes f32 or bf16")?;
    let norm = parse(&args.norm, "`--norm` takes matmul or rows")?;
    let attention = parse(&args.attention, "`--attention` takes module or naive")?;
    // A flag given applies to every row; the rest are each phase's defaults.
    let pick = |d: Kernels| Kernels {
        conv: conv.unwrap_or(d.conv),
        compute: compute.unwrap_or(d.compute),
        norm: norm.unwrap_or(d.norm),
        attention: attention.unwrap_or(d.attention),
        split_k: args.split_k.unwrap_or(d.split_k),
        split_k_dense: args.split_k_dense.unwrap_or(d.split_k_dense),
    };
    anyhow::ensure!(!args.cuda_graph || gpu, "`--cuda-graph` needs a CUDA device (`--device cuda`)");
    let job = model::ModelBench {
        preset: args.preset,
        device,
        kernels: pick(fast_settings(device)),
        train_kernels: pick(training_settings(device)),
        batches: if args.batch.is_empty() { if gpu { vec![1, 16] } else { vec![1, 4] } } else { args.batch },
        train_batch: args.train_batch.unwrap_or(if gpu { 18 } else { 4 }),
        clip_steps: args.clip_steps,
        cuda_graph: args.cuda_graph,
        micro_batch: args.micro_batch,
        repeats: args.repeats.max(1),
        host_profile: args.host_profile.map(HostProfiler::new).transpose()?,
    };
    let rows = dispatch_autodiff(device, args.checkpointing, job)??;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "| preset | device | conv | compute | norm | attention | split-k (conv / dense) | what | batch | median ms | host ms | host CPU ms | CPU ms | TFLOP/s |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for r in &rows {
            let tf = r.tflops.map_or("-".into(), |t| format!("{t:.3}"));
            println!(
                "| {} | {} | {:?} | {:?} | {:?} | {:?} | {} / {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {tf} |",
                r.preset,
                r.device,
                r.kernels.conv,
                r.kernels.compute,
                r.kernels.norm,
                r.kernels.attention,
                r.kernels.split_k,
                r.kernels.split_k_dense,
                r.what,
                r.batch,
                r.timing.ms,
                r.timing.host_ms,
                r.timing.host_cpu_ms,
                r.timing.cpu_ms
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run_ops(args: BenchOpsArgs) -> Result<ExitCode> {
    let device: DeviceSpec = args.device.parse().map_err(|e: String| anyhow!(e))?;
    let repeats = args.repeats.max(1);
    let mut rows = dispatch(device, ops::OpsBench { repeats, only: args.only })?;
    if args.only.is_none() {
        rows.extend(dispatch_autodiff(device, Checkpointing::None, ops::BackwardBench { repeats })?);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("| op | shape | variant | median ms | TFLOP/s |");
        println!("|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {} | {:.3} | {:.2} |", r.op, r.shape, r.variant, r.ms, r.tflops);
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;

    /// The host part's CPU time is the calling thread's: near the wall time for a thread that
    /// computes, near zero for one that sleeps, while a second thread computing meanwhile
    /// counts towards the process's. (Loose bounds: other tests share the two cores.)
    #[test]
    fn host_cpu_time_tells_a_busy_thread_from_a_waiting_one() {
        let device = Default::default();
        let spin = |ms: u64| {
            let t = Instant::now();
            let mut x = 0u64;
            while t.elapsed().as_millis() < ms as u128 {
                x = std::hint::black_box(x.wrapping_add(1));
            }
        };
        let busy = time::<Cpu, _>(&device, 3, || spin(30));
        assert!(busy.host_cpu_ms > 0.3 * busy.host_ms, "a computing thread: {busy:?}");
        let waiting = time::<Cpu, _>(&device, 3, || {
            std::thread::scope(|s| {
                s.spawn(|| spin(30));
            })
        });
        assert!(waiting.host_ms >= 29.0, "{waiting:?}");
        assert!(waiting.host_cpu_ms < 0.1 * waiting.host_ms, "a thread that waits: {waiting:?}");
        assert!(
            waiting.cpu_ms > 0.3 * waiting.host_ms,
            "the other thread's time is the process's: {waiting:?}"
        );
    }
}
