//! The CPU time each thread of this process has run, from the kernel's scheduler accounting
//! (`/proc/self/task/TID/schedstat`, in nanoseconds). Unlike a sampling profiler's shares, it
//! counts the time spent in every library, libc's allocator and copies included.

use std::collections::BTreeMap;

/// Each live thread's CPU time so far, by thread id: its name and nanoseconds. Empty where the
/// kernel keeps no such accounting.
pub fn thread_cpu_ns() -> BTreeMap<u32, (String, u64)> {
    let mut threads = BTreeMap::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return threads };
    for task in tasks.flatten() {
        let Some(tid) = task.file_name().to_str().and_then(|t| t.parse().ok()) else { continue };
        let read = |file| std::fs::read_to_string(task.path().join(file)).ok();
        // (A thread that ends between the listing and the reads is skipped.)
        let Some(ns) = read("schedstat").and_then(|s| s.split_whitespace().next()?.parse().ok()) else {
            continue;
        };
        let name = read("comm").map(|s| s.trim_end().to_string()).unwrap_or_default();
        threads.insert(tid, (name, ns));
    }
    threads
}

/// The CPU time in ms each thread ran between two readings of [`thread_cpu_ns`], most first,
/// with its name. A thread that started in between counts from zero; one that ended is missing.
pub fn cpu_ms_between(
    before: &BTreeMap<u32, (String, u64)>,
    after: &BTreeMap<u32, (String, u64)>,
) -> Vec<(u32, String, f64)> {
    let mut ran: Vec<_> = after
        .iter()
        .map(|(&tid, (name, ns))| {
            let start = before.get(&tid).map_or(0, |(_, ns)| *ns);
            (tid, name.clone(), ns.saturating_sub(start) as f64 / 1e6)
        })
        .collect();
    ran.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.0.cmp(&b.0)));
    ran
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    #[test]
    fn a_spinning_thread_is_told_from_a_sleeping_one() {
        let before = thread_cpu_ns();
        assert!(!before.is_empty(), "no /proc/self/task/*/schedstat on this kernel");
        let spinner = std::thread::Builder::new()
            .name("spinner".into())
            .spawn(|| {
                let until = Instant::now() + Duration::from_millis(300);
                while Instant::now() < until {
                    std::hint::spin_loop();
                }
                // Still alive at the second reading.
                std::thread::sleep(Duration::from_millis(400));
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(500));
        let ran = cpu_ms_between(&before, &thread_cpu_ns());
        spinner.join().unwrap();
        let me = unsafe { libc::gettid() } as u32;
        let spun = ran.iter().find(|(_, name, _)| name == "spinner").expect("the spinner is listed");
        let slept = ran.iter().find(|(tid, ..)| *tid == me).expect("this thread is listed");
        assert!(spun.2 > 200.0, "{ran:?}");
        assert!(slept.2 < 100.0, "{ran:?}");
    }
}
