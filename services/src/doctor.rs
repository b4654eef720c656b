//! `mmsim doctor`: checks this machine against what a pipeline needs, and finds the leftovers of
//! crashed runs. Every finding says what to do about it.

use std::collections::{BTreeMap, HashSet};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;
use nix::sys::resource::{Resource, getrlimit};
use nix::sys::statvfs::statvfs;

use crate::cli::DoctorArgs;
use crate::plan::TopicPlan;
use crate::run_dir::{self, RunDir, STATE_FILE};
use crate::supervisor::RunState;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Ok,
    Warn,
    Fail,
}

#[derive(Debug)]
pub struct Finding {
    pub level: Level,
    pub what: String,
    pub hint: Option<String>,
}

fn finding(level: Level, what: impl Into<String>, hint: Option<String>) -> Finding {
    Finding { level, what: what.into(), hint }
}

/// File descriptors one service process may hold: a listener, notifier and shared-memory
/// mapping per port, plus the WaitSet and logs.
const FDS_PER_PORT: u64 = 6;

pub fn run(args: DoctorArgs) -> Result<ExitCode> {
    let mut findings = Vec::new();
    let plan = match crate::pipeline_file::load(&args.pipeline) {
        Ok(p) => {
            match crate::geometry::of_pipeline(&p).and_then(|g| Ok(TopicPlan::derive(&p, g.as_ref())?)) {
                Ok(plan) => Some((p, plan)),
                Err(e) => {
                    findings.push(finding(
                        Level::Warn,
                        format!("cannot size the pipeline `{}`: {e:#}", args.pipeline.display()),
                        Some("fix the pipeline first; shared-memory needs are not checked".into()),
                    ));
                    None
                }
            }
        }
        Err(e) => {
            findings.push(finding(
                Level::Warn,
                e.to_string(),
                Some("fix the pipeline; shared-memory needs are not checked".into()),
            ));
            None
        }
    };
    if let Some((pipeline, plan)) = &plan {
        findings.push(check_shm(plan));
        findings.push(check_fds(pipeline, plan));
    }
    findings.extend(check_stale(&run_dir::base_dir(), args.fix));
    findings.push(check_tool(
        "ffmpeg",
        "mmsim prepare and mmsim synth encode and decode video with it",
        "sudo apt-get install -y ffmpeg",
    ));

    let worst = findings.iter().map(|f| f.level).max().unwrap_or(Level::Ok);
    for f in &findings {
        let tag = match f.level {
            Level::Ok => "ok  ",
            Level::Warn => "warn",
            Level::Fail => "FAIL",
        };
        println!("{tag}  {}", f.what);
        if let Some(h) = &f.hint {
            println!("      hint: {h}");
        }
    }
    Ok(if worst == Level::Fail { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

fn check_shm(plan: &TopicPlan) -> Finding {
    let need = plan.worst_case_bytes();
    match statvfs("/dev/shm") {
        Ok(st) => {
            let free = st.blocks_available() * st.fragment_size();
            let shown = format!(
                "/dev/shm has {} free; the pipeline needs at most {} ({} topics)",
                human(free),
                human(need),
                plan.topics.len()
            );
            if free >= need {
                finding(Level::Ok, shown, None)
            } else {
                finding(
                    Level::Fail,
                    shown,
                    Some(format!(
                        "grow it, e.g. `sudo mount -o remount,size={}M /dev/shm`, or remove stale runs with `mmsim doctor --fix`",
                        need / (1 << 20) * 2 + 64
                    )),
                )
            }
        }
        Err(e) => finding(
            Level::Fail,
            format!("/dev/shm is not usable: {e}"),
            Some(
                "iceoryx2 needs a tmpfs at /dev/shm; mount one with `sudo mount -t tmpfs tmpfs /dev/shm`"
                    .into(),
            ),
        ),
    }
}

fn check_fds(pipeline: &shared_types::pipeline::Pipeline, plan: &TopicPlan) -> Finding {
    let widest = pipeline
        .enabled()
        .map(|s| {
            let ports = if s.inputs.iter().any(|i| i == shared_types::topic::WILDCARD) {
                plan.topics.len()
            } else {
                s.inputs.len() + s.outputs.len() + 2
            };
            ports as u64 * FDS_PER_PORT + 32
        })
        .max()
        .unwrap_or(64);
    match getrlimit(Resource::RLIMIT_NOFILE) {
        Ok((soft, hard)) => {
            let shown =
                format!("open-file limit is {soft} (hard {hard}); the widest service needs about {widest}");
            if soft >= widest {
                finding(Level::Ok, shown, None)
            } else {
                finding(
                    Level::Fail,
                    shown,
                    Some(format!(
                        "raise it with `ulimit -n {}` before `mmsim up`",
                        widest.next_power_of_two().min(hard)
                    )),
                )
            }
        }
        Err(e) => finding(Level::Warn, format!("cannot read the open-file limit: {e}"), None),
    }
}

fn pid_alive(pid: u32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), None).is_ok()
}

/// The files under `/dev/shm` that some process maps or holds open (of the processes this user
/// may inspect): a run's, whichever run base it has, while any of its processes lives.
fn shm_in_use() -> HashSet<PathBuf> {
    let mut used = HashSet::new();
    let Ok(procs) = fs::read_dir("/proc") else { return used };
    for p in procs.filter_map(Result::ok) {
        if !p.file_name().to_string_lossy().bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if let Ok(maps) = fs::read_to_string(p.path().join("maps")) {
            for line in maps.lines() {
                if let Some(at) = line.find("/dev/shm/") {
                    used.insert(PathBuf::from(line[at..].trim_end_matches(" (deleted)")));
                }
            }
        }
        if let Ok(fds) = fs::read_dir(p.path().join("fd")) {
            for fd in fds.filter_map(Result::ok) {
                if let Ok(target) = fs::read_link(fd.path())
                    && target.starts_with("/dev/shm")
                {
                    used.insert(target);
                }
            }
        }
    }
    used
}

/// Runs under `base` whose supervisor is gone but whose resources remain, and shared-memory
/// files of runs that no longer exist. A run any of whose files a live process uses is not
/// stale: it may belong to another run base, or be a supervisor's orphaned services.
fn check_stale(base: &Path, fix: bool) -> Vec<Finding> {
    let mut out = Vec::new();
    let mut live_prefixes = Vec::new();
    let mut stale: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    if let Ok(entries) = fs::read_dir(base) {
        for e in entries.filter_map(Result::ok) {
            let path = e.path();
            if !path.is_dir() || path.file_name().is_some_and(|n| n == "latest") {
                continue;
            }
            let Ok(run) = RunDir::open(&path) else { continue };
            let state: Option<RunState> = run.read_json(STATE_FILE).ok();
            // A supervisor holds its run's lock (one starting a resumed run has no state yet).
            let locked = matches!(run.lock(), Err(crate::run_dir::RunDirError::Locked(_)));
            let alive = locked || state.as_ref().is_some_and(|s| s.running && pid_alive(s.supervisor_pid));
            if alive {
                live_prefixes.push(run.shm_prefix());
                continue;
            }
            let mut files = run_dir::shm_files(&run.shm_prefix());
            if run.file("iox2").exists() {
                files.push(run.file("iox2"));
            }
            if !files.is_empty() {
                stale.insert(run.id.clone(), files);
            }
        }
    }
    // Files of runs whose directory is gone entirely.
    if let Ok(entries) = fs::read_dir("/dev/shm") {
        for e in entries.filter_map(Result::ok) {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(id) = name.strip_prefix("mm").and_then(|r| r.get(..8)) else { continue };
            if !id.bytes().all(|b| b.is_ascii_hexdigit()) || name.as_bytes().get(10) != Some(&b'_') {
                continue;
            }
            if live_prefixes.iter().any(|p| name.starts_with(p)) || base.join(id).exists() {
                continue;
            }
            stale.entry(id.to_string()).or_default().push(e.path());
        }
    }
    let used = shm_in_use();
    stale.retain(|id, files| {
        let Some(f) = files.iter().find(|f| used.contains(*f)) else { return true };
        out.push(finding(
            Level::Ok,
            format!("run {id} has no supervisor here, but a live process uses `{}`: left alone", f.display()),
            None,
        ));
        false
    });
    if stale.is_empty() {
        out.push(finding(Level::Ok, "no stale resources of crashed runs", None));
        return out;
    }
    for (id, files) in stale {
        if fix {
            let mut removed = 0;
            for f in &files {
                let ok = if f.is_dir() { fs::remove_dir_all(f).is_ok() } else { fs::remove_file(f).is_ok() };
                removed += ok as usize;
            }
            out.push(finding(
                Level::Ok,
                format!("removed {removed} stale resources of crashed run {id}"),
                None,
            ));
        } else {
            out.push(finding(
                Level::Warn,
                format!("crashed run {id} left {} resources (e.g. `{}`)", files.len(), files[0].display()),
                Some("remove them with `mmsim doctor --fix`".into()),
            ));
        }
    }
    out
}

fn check_tool(name: &str, why: &str, install: &str) -> Finding {
    let found = std::process::Command::new(name)
        .arg("-version")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok();
    if found {
        finding(Level::Ok, format!("`{name}` is installed"), None)
    } else {
        finding(
            Level::Warn,
            format!("`{name}` is not installed; {why}"),
            Some(format!("install it with `{install}`")),
        )
    }
}

fn human(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u < UNITS.len() - 1 {
        v /= 1024.0;
        u += 1;
    }
    format!("{v:.1} {}", UNITS[u])
}
