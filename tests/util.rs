//! Helpers shared by the end-to-end tests.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, MutexGuard, Once};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Tests edit HDF5 files while other tests spawn processes, and a child inherits (until it
/// ends) the flock of any file open at its fork: HDF5's advisory locks would make unrelated
/// tests fail at random. The tests therefore run HDF5 without file locking, children included.
pub fn no_hdf5_locks() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: set once, before this process's tests open HDF5 files or spawn children.
    ONCE.call_once(|| unsafe { std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE") });
}

/// Held by the test that loads both cores for minutes (the held-out training) and by the one
/// whose assertion needs the pipeline at its usual speed: the backlog test's clip time must stay
/// between a quarter of its stall timeout and the whole of it, a window that the training's load
/// can close. (Its first loss beside the training, 2 of 16 clips, was at least partly the
/// sampler's cap, fixed in `c9b3f6f`, which lost clips with the test alone too.)
pub fn cpu_to_itself() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    // A test that failed holding it has let go of the CPU all the same.
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// The `mmsim` binary under test.
pub fn mmsim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mmsim"))
}

/// A scratch directory with its own run base, so tests never see each other's runs. A failing
/// test keeps it (its path is printed), with the run's service logs, for inspection.
pub struct Scratch {
    pub dir: tempfile::TempDir,
}

impl Drop for Scratch {
    fn drop(&mut self) {
        // A failed test keeps its files; `MMSIM_TEST_KEEP=1` keeps a passing test's too.
        if std::thread::panicking() || std::env::var_os("MMSIM_TEST_KEEP").is_some() {
            self.dir.disable_cleanup(true);
            eprintln!("kept for inspection: {}", self.dir.path().display());
        }
    }
}

impl Scratch {
    pub fn new() -> Self {
        Self { dir: tempfile::tempdir().expect("temp dir") }
    }

    /// A scratch directory for a fixture held in a `static`, which is never dropped: it is
    /// removed when the test process exits instead (each run left its 75-130 MB fixtures in
    /// the temp folder before).
    pub fn shared() -> Self {
        static DIRS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
        static ONCE: Once = Once::new();
        extern "C" fn remove_dirs() {
            if std::env::var_os("MMSIM_TEST_KEEP").is_some() {
                return;
            }
            if let Ok(dirs) = DIRS.lock() {
                for d in dirs.iter() {
                    let _ = fs::remove_dir_all(d);
                }
            }
        }
        // SAFETY: `remove_dirs` is an `extern "C"` function that neither unwinds nor returns
        // anything; libc calls it once, at `exit`.
        ONCE.call_once(|| unsafe {
            libc::atexit(remove_dirs);
        });
        let s = Self::new();
        DIRS.lock().unwrap().push(s.dir.path().to_path_buf());
        s
    }

    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }

    pub fn runs(&self) -> PathBuf {
        self.path("runs")
    }

    pub fn write(&self, rel: &str, text: &str) -> PathBuf {
        let p = self.path(rel);
        fs::write(&p, text).expect("write");
        p
    }

    /// `mmsim <args>` with this scratch's run base, output captured; the services log at
    /// `info` unless `MMSIM_TEST_LOG` gives another `RUST_LOG` filter.
    pub fn cmd(&self, args: &[&str]) -> Command {
        no_hdf5_locks();
        let mut c = mmsim();
        c.args(args)
            .current_dir(self.dir.path())
            .env("MMSIM_RUN_BASE", self.runs())
            .env("RUST_LOG", std::env::var("MMSIM_TEST_LOG").unwrap_or("info,iceoryx2=warn".into()));
        c
    }

    /// Starts `mmsim up <pipeline> --quiet` in the background, its stderr in `up.log`.
    pub fn up(&self, pipeline: &Path, extra: &[&str]) -> Child {
        let log = fs::File::create(self.path("up.log")).expect("log");
        let mut args = vec!["up", pipeline.to_str().unwrap(), "--quiet"];
        args.extend_from_slice(extra);
        self.cmd(&args).stdout(Stdio::null()).stderr(log).spawn().expect("spawn mmsim up")
    }

    /// Runs `mmsim ARGS` to its end (within `timeout`), its stderr in `<name>.log`; returns the
    /// status and that log.
    pub fn run_logged(&self, args: &[&str], name: &str, timeout: Duration) -> (ExitStatus, String) {
        let path = self.path(&format!("{name}.log"));
        let log = fs::File::create(&path).expect("log");
        let mut child = self.cmd(args).stdout(Stdio::null()).stderr(log).spawn().expect("spawn mmsim");
        let read = || fs::read_to_string(&path).unwrap_or_default();
        let status = wait_child(&mut child, timeout, read);
        (status, read())
    }

    pub fn up_log(&self) -> String {
        fs::read_to_string(self.path("up.log")).unwrap_or_default()
    }

    /// The latest run's directory.
    pub fn run_dir(&self) -> PathBuf {
        fs::canonicalize(self.runs().join("latest")).expect("a run exists")
    }

    /// The latest run's `state.json`, once it exists.
    pub fn state(&self) -> Option<Value> {
        let text = fs::read_to_string(self.runs().join("latest/state.json")).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Polls the state until `pred` holds.
    pub fn wait_state(&self, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let start = Instant::now();
        loop {
            if let Some(s) = self.state()
                && pred(&s)
            {
                return s;
            }
            assert!(start.elapsed() < timeout, "state not reached in {timeout:?}; log:\n{}", self.up_log());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A JSON file the run wrote, e.g. a pattern sink's report.
    /// The latest run's JSON file `name`, once it exists and parses.
    pub fn run_json_opt(&self, name: &str) -> Option<Value> {
        serde_json::from_str(&fs::read_to_string(self.runs().join("latest").join(name)).ok()?).ok()
    }

    pub fn run_json(&self, name: &str) -> Value {
        let text = fs::read_to_string(self.run_dir().join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}\n{}", self.up_log()));
        serde_json::from_str(&text).expect("json")
    }
}

/// The state entry of service `name`.
pub fn service<'a>(state: &'a Value, name: &str) -> &'a Value {
    state["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no service {name} in {state}"))
}

pub fn pid_of(state: &Value, name: &str) -> Option<i32> {
    service(state, name)["pid"].as_i64().map(|p| p as i32)
}

pub fn alive(pid: i32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None).is_ok()
}

pub fn signal(pid: i32, sig: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), sig).expect("signal");
}

/// Waits for a child with a timeout; kills it and panics on timeout.
pub fn wait_child(child: &mut Child, timeout: Duration, log: impl Fn() -> String) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            return status;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            panic!("process did not end within {timeout:?}; log:\n{}", log());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Shared-memory files of the run with id `id`.
pub fn shm_files_of(id: &str) -> Vec<String> {
    fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&format!("mm{id}_")))
                .collect()
        })
        .unwrap_or_default()
}
