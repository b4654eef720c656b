//! `mmsim bench model --host-profile DIR`: where the host's time goes while a row's timed calls
//! run, by sampling the process's CPU time (pprof-rs, every thread). On the GPU a batch-1
//! denoising step returns about when the device finishes it (`host_ms` near `ms`): the profile
//! says whether the host spends that time issuing work (burn, CubeCL) or waiting in the driver.
//!
//! Each profiled row writes `DIR/NAME.svg` (a flame graph) and `DIR/NAME.txt` (each thread's CPU
//! time as the kernel counted it, the samples by thread and by crate, and the functions holding
//! the most samples). Built only with the `host-profile` feature (`scripts/build-gpu.sh` has it);
//! without it the flag is refused.

use std::path::PathBuf;

use anyhow::Result;

/// Samples asked for per second of CPU time.
#[cfg(feature = "host-profile")]
const FREQUENCY: i32 = 1999;

pub struct HostProfiler {
    // (Never built without the feature: `new` refuses.)
    #[cfg_attr(not(feature = "host-profile"), allow(dead_code))]
    dir: PathBuf,
}

impl HostProfiler {
    pub fn new(dir: PathBuf) -> Result<Self> {
        if !cfg!(feature = "host-profile") {
            anyhow::bail!(
                "--host-profile: this mmsim was built without the `host-profile` feature \
                 (rebuild with `--features host-profile`; scripts/build-gpu.sh includes it)"
            );
        }
        std::fs::create_dir_all(&dir)
            .map_err(|e| anyhow::anyhow!("--host-profile: cannot create {}: {e}", dir.display()))?;
        Ok(Self { dir })
    }

    /// Runs `f` under the sampler and writes the profile as `name`.
    #[cfg(feature = "host-profile")]
    pub fn profile<T>(&self, name: &str, f: impl FnOnce() -> T) -> Result<T> {
        let guard = pprof::ProfilerGuardBuilder::default()
            .frequency(FREQUENCY)
            // Unwinding through these from a signal handler can deadlock (pprof-rs's advice).
            .blocklist(&["libc", "libgcc", "pthread", "vdso"])
            .build()?;
        let threads0 = super::threads::thread_cpu_ns();
        let out = f();
        let ran = super::threads::cpu_ms_between(&threads0, &super::threads::thread_cpu_ns());
        let report = guard.report().build()?;
        drop(guard);
        let svg = self.dir.join(format!("{name}.svg"));
        report.flamegraph(std::fs::File::create(&svg)?)?;
        let txt = self.dir.join(format!("{name}.txt"));
        std::fs::write(&txt, summary(name, &report, &ran))?;
        tracing::info!(svg = %svg.display(), txt = %txt.display(), "host profile");
        Ok(out)
    }

    #[cfg(not(feature = "host-profile"))]
    pub fn profile<T>(&self, _name: &str, _f: impl FnOnce() -> T) -> Result<T> {
        unreachable!("HostProfiler::new refuses to build without the host-profile feature")
    }
}

/// Each thread's CPU time as the kernel counted it (`ran`), then the samples by thread and by
/// crate, and the functions with the most samples of their own (leaf) and on their stacks
/// (inclusive: counted once per stack).
#[cfg(feature = "host-profile")]
fn summary(name: &str, report: &pprof::Report, ran: &[(u32, String, f64)]) -> String {
    use std::collections::{HashMap, HashSet};
    use std::fmt::Write;

    const TOP: usize = 60;
    let total: isize = report.data.values().sum();
    let (mut threads, mut crates, mut own, mut inclusive) =
        (HashMap::new(), HashMap::new(), HashMap::new(), HashMap::new());
    for (frames, &n) in &report.data {
        *threads.entry(frames.thread_name_or_id()).or_default() += n;
        // frames[0] is the leaf; within a frame, the innermost inlined function comes first.
        let names: Vec<String> = frames.frames.iter().flatten().map(|s| s.name()).collect();
        if let Some(leaf) = names.first() {
            *own.entry(leaf.clone()).or_default() += n;
        }
        let krate = names.iter().find_map(|f| crate_of(f)).unwrap_or("(no Rust frame)");
        *crates.entry(krate.to_string()).or_default() += n;
        for f in names.into_iter().collect::<HashSet<_>>() {
            *inclusive.entry(f).or_default() += n;
        }
    }
    let pct = |n: isize| 100.0 * n as f64 / total.max(1) as f64;
    let sorted = |m: HashMap<String, isize>| {
        let mut v: Vec<_> = m.into_iter().collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        v
    };
    let mut s = String::new();
    // (The sampling timer's resolution is the kernel's tick: the rate can be well under the
    // one asked for, so the samples are given with the wall time they cover.)
    let _ = writeln!(
        s,
        "# host profile: {name}\n{total} samples of CPU time over {:.3} s of wall time (asked for {} Hz)",
        report.timing.duration.as_secs_f64(),
        report.timing.frequency
    );
    // The samples under-count threads that spend their time in libc (malloc, memcpy): pprof-rs
    // drops a sample taken there. The kernel's accounting does not.
    let wall_ms = report.timing.duration.as_secs_f64() * 1e3;
    let _ = writeln!(s, "\n## CPU time by thread (the kernel's accounting, every library counted)");
    if ran.is_empty() {
        let _ = writeln!(s, "(not available: no /proc/self/task/*/schedstat)");
    }
    for (tid, thread, ms) in ran.iter().filter(|(.., ms)| *ms >= 0.01 * wall_ms) {
        let _ =
            writeln!(s, "{ms:10.1} ms  {:5.1} % of the wall time  {thread} ({tid})", 100.0 * ms / wall_ms);
    }
    let mut section = |title: &str, rows: Vec<(String, isize)>| {
        let _ = writeln!(s, "\n## {title}");
        for (what, n) in rows.into_iter().take(TOP) {
            let _ = writeln!(s, "{:6.1} %  {}", pct(n), shorten(&what));
        }
    };
    section("samples by thread", sorted(threads));
    section("by crate (the innermost frame that names one)", sorted(crates));
    section("functions by own samples", sorted(own));
    section("functions by inclusive samples", sorted(inclusive));
    s
}

/// The crate a demangled path starts with (`<burn_fusion::X as Y>::f` → `burn_fusion`), if the
/// name is a plain path outside the standard library (whose generic wrappers and copies are
/// counted to the crate that called them).
#[cfg(feature = "host-profile")]
fn crate_of(name: &str) -> Option<&str> {
    let path = name.trim_start_matches(['<', '&']).trim_start_matches("dyn ");
    let (krate, _) = path.split_once("::")?;
    let plain = !krate.is_empty() && krate.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    (plain && !matches!(krate, "core" | "alloc" | "std")).then_some(krate)
}

/// A demangled name cut to a readable length (burn's generic paths run to kilobytes).
#[cfg(feature = "host-profile")]
fn shorten(name: &str) -> String {
    const MAX: usize = 220;
    match name.char_indices().nth(MAX) {
        Some((i, _)) => format!("{}…", &name[..i]),
        None => name.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(not(feature = "host-profile"))]
    #[test]
    fn refused_without_the_feature() {
        let dir = tempfile::tempdir().unwrap();
        let err = HostProfiler::new(dir.path().join("p")).err().expect("the flag must be refused");
        assert!(err.to_string().contains("`host-profile` feature"), "{err}");
    }

    #[cfg(feature = "host-profile")]
    #[test]
    fn profiles_name_the_work_that_took_the_time() {
        #[inline(never)]
        fn spin_for_the_profiler() -> u64 {
            let until = std::time::Instant::now() + std::time::Duration::from_millis(400);
            let mut x = 1u64;
            // (Mostly arithmetic: the clock's own frames are in the vDSO, which is not sampled.)
            while std::time::Instant::now() < until {
                for _ in 0..100_000 {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }
            x
        }
        let dir = tempfile::tempdir().unwrap();
        let profiler = HostProfiler::new(dir.path().to_path_buf()).unwrap();
        profiler.profile("spin", spin_for_the_profiler).unwrap();
        let txt = std::fs::read_to_string(dir.path().join("spin.txt")).unwrap();
        // The spin holds nearly every sample on its stack (its leaf may be an inlined helper).
        let inclusive = txt.split("## functions by inclusive samples").nth(1).unwrap();
        let spin = inclusive.lines().find(|l| l.ends_with("spin_for_the_profiler")).expect(&txt);
        let share: f64 = spin.split('%').next().unwrap().trim().parse().unwrap();
        assert!(share > 90.0, "{spin}\n{txt}");
        // The calling thread ran the whole call, by the kernel's count too.
        let ran = txt.split("## CPU time by thread").nth(1).unwrap().lines().nth(1).expect(&txt);
        let until_share = ran.split(" % of the wall time").next().unwrap();
        let wall: f64 = until_share.split_whitespace().last().unwrap().parse().unwrap();
        assert!(wall > 80.0, "{ran}\n{txt}");
        assert!(std::fs::metadata(dir.path().join("spin.svg")).unwrap().len() > 1000);
    }

    #[cfg(feature = "host-profile")]
    #[test]
    fn crates_are_read_from_plain_paths() {
        assert_eq!(crate_of("<burn_fusion::stream::X as core::ops::Drop>::drop"), Some("burn_fusion"));
        assert_eq!(crate_of("cubecl_cuda::compute::server::launch"), Some("cubecl_cuda"));
        assert_eq!(crate_of("core::ptr::drop_in_place<u8>"), None);
        assert_eq!(crate_of("forward<burn_flex::Flex>"), None);
        assert_eq!(crate_of("cuLaunchKernel"), None);
    }
}
