//! A run's private directory, and the iceoryx2 configuration that isolates it.
//!
//! Every `mmsim up` gets a directory `<base>/<id>` holding the validated pipeline, the topic
//! plan, the supervisor's state (for `mmsim ps`), its control socket and iceoryx2's management
//! files. Its shared-memory segments carry the prefix `mm<id>_`, so two runs (or two tests) on
//! one machine never see each other's services.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use serde::{Serialize, de::DeserializeOwned};
use shared_types::pipeline::Pipeline;

use crate::plan::TopicPlan;

pub const PIPELINE_FILE: &str = "pipeline.json";
pub const PLAN_FILE: &str = "plan.json";
pub const STATE_FILE: &str = "state.json";
pub const CONTROL_SOCKET: &str = "control.sock";
const LOCK_FILE: &str = "supervisor.lock";
const LATEST: &str = "latest";

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("cannot use run directory `{}`", .0.display())]
    Io(PathBuf, #[source] std::io::Error),
    #[error("run file `{}` is not valid: {}", .0.display(), .1)]
    Parse(PathBuf, String),
    #[error("no run found under `{}`; start one with `mmsim up`", .0.display())]
    NoRun(PathBuf),
    #[error("iceoryx2 configuration for `{}`: {}", .0.display(), .1)]
    Iceoryx(PathBuf, String),
    #[error("run `{}` is supervised by a live process (it holds the run's lock)", .0.display())]
    Locked(PathBuf),
}

/// A run's lock, held until dropped (see [`RunDir::lock`]).
#[derive(Debug)]
pub struct RunLock {
    _file: fs::File,
}

/// Where runs live: `$MMSIM_RUN_BASE`, else `/tmp/mmsim-<uid>`.
pub fn base_dir() -> PathBuf {
    std::env::var_os("MMSIM_RUN_BASE")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(format!("/tmp/mmsim-{}", nix::unistd::getuid())))
}

#[derive(Debug, Clone)]
pub struct RunDir {
    pub path: PathBuf,
    pub id: String,
}

impl RunDir {
    /// Creates a fresh run directory under `base` and points `<base>/latest` at it.
    pub fn create(base: &Path) -> Result<Self, RunDirError> {
        let io = |e| RunDirError::Io(base.to_path_buf(), e);
        fs::create_dir_all(base).map_err(io)?;
        let id = format!("{:08x}", rand::random::<u32>());
        let path = base.join(&id);
        fs::create_dir(&path).map_err(io)?;
        fs::create_dir(path.join("iox2")).map_err(io)?;
        let link = base.join(LATEST);
        let _ = fs::remove_file(&link);
        let _ = std::os::unix::fs::symlink(&id, &link);
        Ok(Self { path, id })
    }

    /// Opens an existing run directory.
    pub fn open(path: &Path) -> Result<Self, RunDirError> {
        let path = fs::canonicalize(path).map_err(|e| RunDirError::Io(path.to_path_buf(), e))?;
        let id = path
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| RunDirError::Parse(path.clone(), "no run id in the path".into()))?
            .to_string();
        Ok(Self { path, id })
    }

    /// The whole lines of the run's journal `name` (none if it does not exist), read without
    /// touching the file: a last line being written by a live process is left out.
    pub fn journal_lines(&self, name: &str) -> Result<Vec<String>, RunDirError> {
        let text = read_if_exists(&self.file(name))?;
        Ok(whole_lines(&text).lines().map(str::to_string).collect())
    }

    /// Replaces the run's journal `name` with `lines`, at once (see [`write_atomic`]).
    pub fn replace_journal(&self, name: &str, lines: &[&str]) -> Result<(), RunDirError> {
        let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
        write_atomic(&self.file(name), text.as_bytes())
    }

    /// Takes the run's lock, which its supervisor holds for as long as it lives; fails with
    /// [`RunDirError::Locked`] while another process holds it.
    pub fn lock(&self) -> Result<RunLock, RunDirError> {
        let path = self.file(LOCK_FILE);
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| RunDirError::Io(path.clone(), e))?;
        match file.try_lock() {
            Ok(()) => Ok(RunLock { _file: file }),
            Err(fs::TryLockError::WouldBlock) => Err(RunDirError::Locked(self.path.clone())),
            Err(fs::TryLockError::Error(e)) => Err(RunDirError::Io(path, e)),
        }
    }

    /// Makes an ended run's directory ready for its services to start again: the iceoryx2
    /// resources and control socket a crashed supervisor left are removed, the readiness marks
    /// of the processes that ended are cleared, and `latest` points at the run.
    pub fn reopen(&self) -> Result<(), RunDirError> {
        let io = |p: PathBuf| move |e| RunDirError::Io(p, e);
        for f in shm_files(&self.shm_prefix()) {
            fs::remove_file(&f).map_err(io(f.clone()))?;
        }
        for dir in ["iox2", "ready"] {
            let d = self.file(dir);
            if d.exists() {
                fs::remove_dir_all(&d).map_err(io(d.clone()))?;
            }
        }
        fs::create_dir(self.file("iox2")).map_err(io(self.file("iox2")))?;
        let socket = self.file(CONTROL_SOCKET);
        if socket.exists() {
            fs::remove_file(&socket).map_err(io(socket.clone()))?;
        }
        if let Some(base) = self.path.parent() {
            let link = base.join(LATEST);
            let _ = fs::remove_file(&link);
            let _ = std::os::unix::fs::symlink(&self.id, &link);
        }
        Ok(())
    }

    /// The most recent run under `base`.
    pub fn latest(base: &Path) -> Result<Self, RunDirError> {
        let link = base.join(LATEST);
        if !link.exists() {
            return Err(RunDirError::NoRun(base.to_path_buf()));
        }
        Self::open(&link)
    }

    /// The iceoryx2 configuration of this run: its own root path and shared-memory prefix.
    pub fn iceoryx_config(&self) -> Result<Config, RunDirError> {
        let err = |e: String| RunDirError::Iceoryx(self.path.clone(), e);
        let mut cfg = Config::default();
        cfg.global.prefix =
            FileName::new(self.shm_prefix().as_bytes()).map_err(|e| err(format!("prefix: {e:?}")))?;
        let mut root = self.path.join("iox2").to_string_lossy().into_owned();
        root.push('/');
        cfg.global.set_root_path(
            &iceoryx2::prelude::Path::new(root.as_bytes()).map_err(|e| err(format!("root path: {e:?}")))?,
        );
        Ok(cfg)
    }

    /// The prefix of every shared-memory file of this run in `/dev/shm`.
    pub fn shm_prefix(&self) -> String {
        format!("mm{}_", self.id)
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    pub fn write_json<T: Serialize>(&self, name: &str, value: &T) -> Result<(), RunDirError> {
        write_json_atomic(&self.file(name), value)
    }

    pub fn read_json<T: DeserializeOwned>(&self, name: &str) -> Result<T, RunDirError> {
        let path = self.file(name);
        let text = fs::read_to_string(&path).map_err(|e| RunDirError::Io(path.clone(), e))?;
        serde_json::from_str(&text).map_err(|e| RunDirError::Parse(path, e.to_string()))
    }

    pub fn pipeline(&self) -> Result<Pipeline, RunDirError> {
        self.read_json(PIPELINE_FILE)
    }

    pub fn plan(&self) -> Result<TopicPlan, RunDirError> {
        self.read_json(PLAN_FILE)
    }

    /// Opens the run's journal `name` for appending, with the lines an earlier process of this
    /// run wrote to it (none for the first).
    pub fn journal(&self, name: &str) -> Result<(Journal, Vec<String>), RunDirError> {
        Journal::open(self.file(name))
    }
}

/// An append-only file of lines, one record a line, that a service restarted after a crash
/// reads back to go on where its predecessor stopped.
pub struct Journal {
    path: PathBuf,
    file: fs::File,
}

/// A journal's whole lines: a line a crash cut short is a record not written.
fn whole_lines(text: &str) -> &str {
    &text[..text.rfind('\n').map_or(0, |i| i + 1)]
}

/// The text of `path`, empty where it does not exist.
fn read_if_exists(path: &Path) -> Result<String, RunDirError> {
    match fs::read_to_string(path) {
        Ok(text) => Ok(text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(String::new()),
        Err(e) => Err(RunDirError::Io(path.to_path_buf(), e)),
    }
}

impl Journal {
    fn open(path: PathBuf) -> Result<(Self, Vec<String>), RunDirError> {
        let io = |e| RunDirError::Io(path.clone(), e);
        let text = read_if_exists(&path)?;
        let file = fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io)?;
        let whole = whole_lines(&text);
        if whole.len() < text.len() {
            // A cut record: cut back, so that the next one starts a line of its own. (Only
            // then: another process of the run may be appending to a whole journal.)
            file.set_len(whole.len() as u64).map_err(io)?;
        }
        let lines = whole.lines().map(str::to_string).collect();
        Ok((Self { path, file }, lines))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends `line` (which holds no newline) in one write, so that a kill cannot leave half
    /// a record for the next one to run into.
    pub fn append(&mut self, line: &str) -> Result<(), RunDirError> {
        debug_assert!(!line.contains('\n'));
        self.file.write_all(format!("{line}\n").as_bytes()).map_err(|e| RunDirError::Io(self.path.clone(), e))
    }
}

/// Writes `value` as JSON to `path` through a temporary file and a rename, so a reader never
/// sees half a file.
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<(), RunDirError> {
    write_atomic(path, &serde_json::to_vec_pretty(value).expect("serializable"))
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunDirError> {
    let io = |e| RunDirError::Io(path.to_path_buf(), e);
    let tmp = path.with_extension("tmp");
    let mut f = fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    fs::rename(&tmp, path).map_err(io)
}

/// Shared-memory files in `/dev/shm` whose names start with `prefix`.
pub fn shm_files(prefix: &str) -> Vec<PathBuf> {
    let Ok(entries) = fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    entries
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_journal_line_cut_short_is_not_a_record() {
        assert_eq!(whole_lines("260\n261\n26"), "260\n261\n");
        assert_eq!(whole_lines("260\n261\n"), "260\n261\n");
        assert_eq!(whole_lines("26"), "");
    }

    #[test]
    fn a_reopened_journal_gives_its_whole_lines_and_appends_after_them() {
        let dir = std::env::temp_dir().join(format!("mmsim-journal-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("j");
        fs::write(&path, "a\nb\nc-cut").unwrap();
        let (mut j, lines) = Journal::open(path.clone()).unwrap();
        assert_eq!(lines, ["a", "b"]);
        j.append("d").unwrap();
        drop(j);
        assert_eq!(fs::read_to_string(&path).unwrap(), "a\nb\nd\n");
        let (_, lines) = Journal::open(path).unwrap();
        assert_eq!(lines, ["a", "b", "d"]);
        fs::remove_dir_all(dir).unwrap();
    }
}
