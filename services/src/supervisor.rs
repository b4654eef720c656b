//! `mmsim up`: starts every declared service as its own process and watches over them.
//!
//! The supervisor reaps its children, restarts them by their policy (with exponential backoff
//! and a maximum), removes the iceoryx2 resources of dead nodes before a restart, swaps a service
//! make-before-break on request, and on Ctrl-C stops everything with a bounded ladder: stop event,
//! then SIGTERM, then SIGKILL, each rung waiting at most `[run].stop_timeout_ms`. Children run in
//! their own process group, so a Ctrl-C in the terminal reaches only the supervisor.

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde::{Deserialize, Serialize};
use shared_types::pipeline::{Pipeline, RestartPolicy, ServiceConfig};
use shared_types::topic;

use crate::plan::{self, TopicPlan};
use crate::run_dir::{self, CONTROL_SOCKET, PIPELINE_FILE, PLAN_FILE, RunDir, RunLock, STATE_FILE};
use crate::service::{EVENT_STOP, EXIT_BAD_INPUT, Ipc, ServiceStats, control_service_name};
use crate::transport::{TensorSubscriber, TransportError};

/// How often the supervisor looks at its children.
const TICK: Duration = Duration::from_millis(25);
/// The longest pause between two restarts of one service.
const MAX_BACKOFF: Duration = Duration::from_secs(30);
/// How long a swapped-in service may take to become ready.
const SWAP_TIMEOUT: Duration = Duration::from_secs(300);

/// Lifecycle of one service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ServiceState {
    Running,
    /// Running, but stopped by a signal (SIGSTOP, Ctrl-Z, a debugger) until it is continued.
    Suspended,
    /// Exited; waiting out its backoff before a restart.
    Restarting,
    /// Exited successfully and is not restarted.
    Exited,
    /// Exited with an error and is not restarted (policy `never` or restarts exhausted).
    Failed,
    /// Stopped by `mmsim stop` or the stop ladder.
    Stopped,
    /// Disabled in `pipeline.toml`.
    Disabled,
}

/// One row of `mmsim ps`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServiceStatus {
    pub name: String,
    pub kind: String,
    pub instance: String,
    pub state: ServiceState,
    pub pid: Option<u32>,
    pub restarts: u32,
    /// How the last process of this service ended, e.g. `exit 0` or `signal SIGKILL`.
    pub last_exit: Option<String>,
    /// Instance names this service has had, oldest first (swaps add one each).
    pub history: Vec<String>,
}

/// The state file `mmsim ps` reads.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunState {
    pub run_id: String,
    pub supervisor_pid: u32,
    pub running: bool,
    /// Ended by Ctrl-C (or SIGTERM) rather than by every service finishing.
    #[serde(default)]
    pub interrupted: bool,
    pub services: Vec<ServiceStatus>,
    /// Cleanups of dead nodes' resources, in order.
    pub cleanups: Vec<String>,
    /// Latest statistics document of each service instance.
    pub stats: BTreeMap<String, ServiceStats>,
}

/// A request on the control socket.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case")]
pub enum Request {
    Swap {
        service: String,
        with: String,
    },
    Stop {
        service: String,
    },
    /// Start a stopped (or ended) service again.
    Start {
        service: String,
    },
}

/// The answer to a [`Request`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Reply {
    pub ok: bool,
    pub message: String,
}

#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error(transparent)]
    RunDir(#[from] run_dir::RunDirError),
    #[error("cannot start service `{service}` from `{}`", .binary.display())]
    Spawn {
        service: String,
        binary: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    #[error("control socket `{}`", .0.display())]
    Socket(PathBuf, #[source] std::io::Error),
    #[error(transparent)]
    Transport(#[from] TransportError),
}

struct Instance {
    name: String,
    child: Child,
    notifier: Option<Notifier<Ipc>>,
    /// The last sign of life the hang watchdog saw: statistics published or CPU time used.
    alive: Liveness,
    /// Set when the watchdog killed it, with why.
    hung: Option<String>,
    /// Since when every service it reads from has ended, and when it was last asked to end.
    orphaned: Option<(Instant, Option<Instant>)>,
}

impl Instance {
    /// Sends `sig` to the instance's process group, which it leads (see `spawn`): a service
    /// started through a wrapper that does not `exec` gets it with the wrapper.
    fn signal(&self, sig: Signal) {
        let _ = kill(Pid::from_raw(-(self.child.id() as i32)), sig);
    }

    /// SIGKILL to its process group, then reaps it.
    fn kill_and_reap(&mut self) {
        self.signal(Signal::SIGKILL);
        let _ = self.child.wait();
    }
}

/// When the hang watchdog last saw a process publish statistics or use CPU time, and how much
/// CPU time it had then.
struct Liveness {
    at: Instant,
    cpu_ticks: Option<u64>,
}

/// A process's user plus system CPU time in clock ticks, and its state letter (`T` when
/// stopped), from `/proc/<pid>/stat`.
fn cpu_and_state(pid: u32) -> Option<(u64, char)> {
    let stat = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name may hold spaces and parentheses: the fields start after the last `)`.
    let fields: Vec<&str> = stat[stat.rfind(')')? + 1..].split_whitespace().collect();
    let state = fields.first()?.chars().next()?;
    // Fields 14 and 15 of proc(5), counted from the state (field 3).
    let ticks = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some((ticks, state))
}

struct Slot {
    config: ServiceConfig,
    status: ServiceStatus,
    current: Option<Instance>,
    restart_at: Option<Instant>,
    /// Whether its last process ended in failure, and whether that was for bad input.
    last_failed: bool,
    bad_input: bool,
    generation: u32,
}

/// A process replaced by a swap, finishing its clips: it gets the stop ladder's later rungs if
/// it takes longer than `[run].stop_timeout_ms` for each.
struct Retiree {
    service: String,
    instance: Instance,
    since: Instant,
    terminated: bool,
}

struct PendingSwap {
    service: String,
    replacement: Instance,
    config: ServiceConfig,
    started: Instant,
    client: UnixStream,
}

/// Options of one supervised run.
pub struct UpOptions {
    /// The executable started for services that do not name their own `binary`.
    pub exe: PathBuf,
    /// Print the live view to stderr.
    pub live: bool,
}

pub struct Supervisor {
    run: RunDir,
    pipeline: Pipeline,
    options: UpOptions,
    node: Node<Ipc>,
    slots: Vec<Slot>,
    stats: TensorSubscriber<u8>,
    latest_stats: BTreeMap<String, ServiceStats>,
    socket: UnixListener,
    swaps: Vec<PendingSwap>,
    retirees: Vec<Retiree>,
    cleanups: Vec<String>,
    last_live: Instant,
    interrupted: bool,
    /// The run's lock, held until the run's resources are gone ([`Self::finish`]).
    lock: Option<RunLock>,
}

impl Supervisor {
    /// Prepares the run directory (pipeline, plan) and the supervisor's own ports.
    pub fn new(
        run: RunDir,
        lock: RunLock,
        pipeline: Pipeline,
        plan: &TopicPlan,
        options: UpOptions,
    ) -> Result<Self, SupervisorError> {
        run.write_json(PIPELINE_FILE, &pipeline)?;
        run.write_json(PLAN_FILE, plan)?;
        let cfg = run.iceoryx_config()?;
        let node = NodeBuilder::new()
            .name(&NodeName::new(plan::SUPERVISOR).expect("valid name"))
            .config(&cfg)
            .create::<Ipc>()
            .map_err(|e| SupervisorError::Iceoryx(format!("cannot create the supervisor's node: {e:?}")))?;
        let stats_spec = plan.get(topic::STATS).expect("the plan always has a stats topic");
        let stats = TensorSubscriber::<u8>::open(&node, stats_spec, stats_spec.slot_of(plan::SUPERVISOR))?;
        let socket_path = run.file(CONTROL_SOCKET);
        let socket =
            UnixListener::bind(&socket_path).map_err(|e| SupervisorError::Socket(socket_path.clone(), e))?;
        socket.set_nonblocking(true).map_err(|e| SupervisorError::Socket(socket_path, e))?;
        fs::create_dir_all(run.file("logs")).map_err(|e| run_dir::RunDirError::Io(run.file("logs"), e))?;
        fs::create_dir_all(run.file("ready")).map_err(|e| run_dir::RunDirError::Io(run.file("ready"), e))?;
        let slots = pipeline
            .services
            .iter()
            .map(|s| Slot {
                config: s.clone(),
                status: ServiceStatus {
                    name: s.name.clone(),
                    kind: s.kind.name().to_string(),
                    instance: s.name.clone(),
                    state: if s.enabled { ServiceState::Exited } else { ServiceState::Disabled },
                    pid: None,
                    restarts: 0,
                    last_exit: None,
                    history: Vec::new(),
                },
                current: None,
                restart_at: None,
                last_failed: false,
                bad_input: false,
                generation: 0,
            })
            .collect();
        Ok(Self {
            run,
            pipeline,
            options,
            node,
            slots,
            stats,
            latest_stats: BTreeMap::new(),
            socket,
            swaps: Vec::new(),
            retirees: Vec::new(),
            cleanups: Vec::new(),
            last_live: Instant::now(),
            interrupted: false,
            lock: Some(lock),
        })
    }

    fn spawn(&self, config: &ServiceConfig, instance: &str) -> Result<Instance, SupervisorError> {
        let binary = config.binary.clone().unwrap_or_else(|| self.options.exe.clone());
        let log_path = self.run.file(&format!("logs/{instance}.log"));
        let log = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| run_dir::RunDirError::Io(log_path.clone(), e))?;
        let log_err = log.try_clone().map_err(|e| run_dir::RunDirError::Io(log_path, e))?;
        let mut cmd = Command::new(&binary);
        cmd.arg("service")
            .arg(config.kind.name())
            .arg("--run-dir")
            .arg(&self.run.path)
            .arg("--name")
            .arg(&config.name)
            .arg("--instance")
            .arg(instance)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log_err)
            .process_group(0);
        if config.nice > 0 {
            let nice = config.nice;
            // SAFETY: between fork and exec the child only makes the setpriority system call.
            unsafe {
                cmd.pre_exec(move || {
                    if libc::setpriority(libc::PRIO_PROCESS, 0, nice) == 0 {
                        Ok(())
                    } else {
                        Err(std::io::Error::last_os_error())
                    }
                });
            }
        }
        let child = cmd.spawn().map_err(|source| SupervisorError::Spawn {
            service: config.name.clone(),
            binary,
            source,
        })?;
        tracing::info!(service = %config.name, %instance, pid = child.id(), "started");
        let notifier = self.control_notifier(instance);
        let alive = Liveness { at: Instant::now(), cpu_ticks: None };
        Ok(Instance { name: instance.to_string(), child, notifier, alive, hung: None, orphaned: None })
    }

    fn control_notifier(&self, instance: &str) -> Option<Notifier<Ipc>> {
        let name = ServiceName::new(&control_service_name(instance)).ok()?;
        let service = self.node.service_builder(&name).event().open_or_create().ok()?;
        service.notifier_builder().create().ok()
    }

    fn start(&mut self, idx: usize) -> Result<(), SupervisorError> {
        let slot = &self.slots[idx];
        let instance = if slot.generation == 0 {
            slot.config.name.clone()
        } else {
            format!("{}@{}", slot.config.name, slot.generation)
        };
        let inst = self.spawn(&slot.config, &instance)?;
        let slot = &mut self.slots[idx];
        slot.status.pid = Some(inst.child.id());
        slot.status.instance = instance.clone();
        slot.status.state = ServiceState::Running;
        slot.status.history.push(instance);
        slot.current = Some(inst);
        slot.restart_at = None;
        Ok(())
    }

    /// Runs until every service has ended or Ctrl-C, then stops everything, also when the
    /// supervisor itself fails. Returns the final state.
    pub fn run(&mut self) -> Result<RunState, SupervisorError> {
        let ran = self.supervise();
        if let Err(e) = &ran {
            tracing::error!("the supervisor failed ({e}); stopping every service");
        }
        self.shutdown();
        // The services' last statistics, published as they ended.
        let drained = self.drain_stats();
        // Written also when the supervisor failed: `mmsim ps` and a waiting study must see the
        // run as ended, not as running with dead processes.
        let written = self.write_state(false);
        ran?;
        drained?;
        written?;
        Ok(self.state(false))
    }

    fn supervise(&mut self) -> Result<(), SupervisorError> {
        for i in 0..self.slots.len() {
            if self.slots[i].config.enabled {
                self.start(i)?;
            }
        }
        self.write_state(true)?;
        loop {
            let interrupted = self.node.wait(TICK).is_err();
            self.reap();
            self.restart_due();
            self.serve_control()?;
            self.progress_swaps();
            self.progress_retirees();
            self.drain_stats()?;
            self.watch_processes();
            self.end_orphans();
            self.write_state(true)?;
            if self.options.live && self.last_live.elapsed() >= Duration::from_secs(1) {
                crate::status_table::print_live(&self.state(true));
                self.last_live = Instant::now();
            }
            let all_done = self.slots.iter().all(|s| s.current.is_none() && s.restart_at.is_none())
                && self.swaps.is_empty();
            if interrupted || all_done {
                if interrupted {
                    tracing::info!("stop requested; stopping every service");
                    self.interrupted = true;
                }
                return Ok(());
            }
        }
    }

    fn reap(&mut self) {
        // First every exit of this tick, so that the restart decisions below see them all.
        let mut ended = Vec::new();
        for (i, slot) in self.slots.iter_mut().enumerate() {
            let Some(inst) = &mut slot.current else { continue };
            let Ok(Some(status)) = inst.child.try_wait() else { continue };
            let how = match &inst.hung {
                Some(why) => format!("{why}; killed ({})", describe_exit(status)),
                None if bad_input(status) => format!("{}: bad input, not restarted", describe_exit(status)),
                None => describe_exit(status),
            };
            tracing::info!(service = %slot.config.name, instance = %inst.name, %how, "exited");
            slot.status.last_exit = Some(how);
            slot.status.pid = None;
            slot.current = None;
            slot.last_failed = !status.success();
            slot.bad_input = bad_input(status);
            let _ = fs::remove_file(self.run.file(&format!("ready/{}", slot.status.instance)));
            if slot.status.state != ServiceState::Stopped {
                ended.push(i);
            }
        }
        if ended.is_empty() {
            return;
        }
        // Then each policy, as if every restart were granted ...
        for &i in &ended {
            let slot = &mut self.slots[i];
            let wants_restart = match slot.config.restart {
                _ if slot.bad_input => false,
                RestartPolicy::Never => false,
                RestartPolicy::OnFailure => slot.last_failed,
                RestartPolicy::Always => true,
            };
            if wants_restart && slot.status.restarts < slot.config.max_restarts {
                let backoff = Duration::from_millis(slot.config.backoff_ms)
                    .saturating_mul(1 << slot.status.restarts.min(16))
                    .min(MAX_BACKOFF);
                slot.restart_at = Some(Instant::now() + backoff);
                slot.status.state = ServiceState::Restarting;
            } else {
                if wants_restart {
                    tracing::error!(service = %slot.config.name, restarts = slot.status.restarts, "gave up after the maximum number of restarts");
                }
                self.settle(i);
            }
        }
        // ... and withdrawn where every service it reads from has ended, whatever their order
        // (also for one already waiting out its backoff when its upstream ends): a new process
        // would wait for their streams for good.
        while let Some(i) =
            (0..self.slots.len()).find(|&i| self.slots[i].restart_at.is_some() && !self.upstream_live(i))
        {
            tracing::warn!(service = %self.slots[i].config.name, "not restarted: every service it reads from has ended");
            self.slots[i].restart_at = None;
            self.settle(i);
        }
        self.cleanup_dead_nodes();
    }

    /// A service that ended and is not restarted: failed or exited by how its process ended.
    fn settle(&mut self, i: usize) {
        let slot = &mut self.slots[i];
        slot.status.state = if slot.last_failed { ServiceState::Failed } else { ServiceState::Exited };
        if slot.last_failed {
            print_log_tail(&self.run.file(&format!("logs/{}.log", slot.status.instance)), &slot.config.name);
        }
    }

    /// Whether slot `i` reads nothing, or some other service publishing what it reads (`*`
    /// reads everything) is running, about to restart, or about to be taken over by a swap's
    /// replacement (which may take over from a process that has ended).
    fn upstream_live(&self, i: usize) -> bool {
        let me = &self.slots[i].config;
        let publishes = |c: &ServiceConfig| c.name != me.name && c.outputs.iter().any(|o| me.subscribes(o));
        me.inputs.is_empty()
            || self
                .slots
                .iter()
                .any(|s| (s.current.is_some() || s.restart_at.is_some()) && publishes(&s.config))
            || self.swaps.iter().any(|w| publishes(&w.config))
    }

    /// Removes the shared-memory resources of every dead node of this run.
    fn cleanup_dead_nodes(&mut self) {
        let cfg = self.node.config().clone();
        let mut removed = Vec::new();
        let _ = Node::<Ipc>::list(&cfg, |state| {
            if let NodeState::Dead(view) = state {
                let name =
                    view.details().as_ref().map(|d| d.name().to_string()).unwrap_or_else(|| "?".into());
                match view.try_remove_stale_resources() {
                    Ok(()) => removed.push(name),
                    Err(e) => tracing::warn!(node = %name, "stale resources not removed: {e:?}"),
                }
            }
            CallbackProgression::Continue
        });
        for name in removed {
            tracing::info!(node = %name, "removed the stale resources of a dead node");
            self.cleanups.push(name);
        }
    }

    fn restart_due(&mut self) {
        let now = Instant::now();
        for i in 0..self.slots.len() {
            let slot = &self.slots[i];
            // A swap under way takes over instead (or, if it fails, the restart follows).
            if slot.restart_at.is_none_or(|t| t > now)
                || self.swaps.iter().any(|w| w.service == slot.config.name)
            {
                continue;
            }
            // Resources of the previous process must be gone before the new one opens its ports.
            self.cleanup_dead_nodes();
            self.slots[i].status.restarts += 1;
            self.slots[i].generation += 1;
            if let Err(e) = self.start(i) {
                tracing::error!(service = %self.slots[i].config.name, "cannot restart: {e}");
                let slot = &mut self.slots[i];
                slot.restart_at = None;
                slot.last_failed = true;
                slot.status.last_exit = Some(format!("not restarted: {e}"));
                slot.status.state = ServiceState::Failed;
            }
        }
    }

    fn serve_control(&mut self) -> Result<(), SupervisorError> {
        loop {
            let stream = match self.socket.accept() {
                Ok((s, _)) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(SupervisorError::Socket(self.run.file(CONTROL_SOCKET), e)),
            };
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_read_timeout(Some(Duration::from_secs(5)));
            let mut line = String::new();
            if BufReader::new(&stream).read_line(&mut line).is_err() {
                continue;
            }
            match serde_json::from_str::<Request>(&line) {
                Ok(Request::Stop { service }) => {
                    let reply = self.stop_service(&service);
                    send_reply(stream, &reply);
                }
                Ok(Request::Start { service }) => {
                    let reply = self.start_service(&service);
                    send_reply(stream, &reply);
                }
                Ok(Request::Swap { service, with }) => {
                    if let Err(reply) =
                        self.begin_swap(&service, &with, stream.try_clone().expect("clone socket"))
                    {
                        send_reply(stream, &reply);
                    }
                }
                Err(e) => send_reply(stream, &Reply { ok: false, message: format!("bad request: {e}") }),
            }
        }
    }

    fn stop_service(&mut self, service: &str) -> Reply {
        let Some(slot) = self.slots.iter_mut().find(|s| s.config.name == service) else {
            return Reply { ok: false, message: format!("no service `{service}` in this run") };
        };
        slot.status.state = ServiceState::Stopped;
        slot.restart_at = None;
        let stopping = match &slot.current {
            Some(inst) => {
                notify_stop(inst);
                Reply { ok: true, message: format!("stopping `{service}` ({})", inst.name) }
            }
            None => Reply { ok: true, message: format!("`{service}` is not running") },
        };
        // A stop outranks a swap under way: its replacement would start the service again.
        if let Some(k) = self.swaps.iter().position(|w| w.service == service) {
            self.abandon_swap(k, format!("`mmsim stop {service}` cancelled the swap"));
        }
        stopping
    }

    fn start_service(&mut self, service: &str) -> Reply {
        let Some(idx) = self.slots.iter().position(|s| s.config.name == service) else {
            return Reply { ok: false, message: format!("no service `{service}` in this run") };
        };
        if self.slots[idx].current.is_some() {
            return Reply { ok: true, message: format!("`{service}` is already running") };
        }
        // Resources of the stopped process must be gone before the new one opens its ports.
        self.cleanup_dead_nodes();
        self.slots[idx].generation += 1;
        match self.start(idx) {
            Ok(()) => Reply {
                ok: true,
                message: format!("`{service}` started as `{}`", self.slots[idx].status.instance),
            },
            Err(e) => Reply { ok: false, message: format!("cannot start `{service}`: {e}") },
        }
    }

    fn begin_swap(&mut self, service: &str, with: &str, client: UnixStream) -> Result<(), Reply> {
        let fail = |message: String| Reply { ok: false, message };
        let idx = self
            .slots
            .iter()
            .position(|s| s.config.name == service)
            .ok_or_else(|| fail(format!("no service `{service}` in this run")))?;
        let slot = &self.slots[idx];
        if slot.current.is_none() || slot.status.state == ServiceState::Stopped {
            return Err(fail(format!("`{service}` is not running; nothing to swap")));
        }
        if self.swaps.iter().any(|s| s.service == service) {
            return Err(fail(format!("a swap of `{service}` is already under way")));
        }
        // The plan gives each topic one publisher more than its services have: one for a
        // replacement, not two.
        if let Some(r) = self.retirees.iter().find(|r| r.service == service) {
            return Err(fail(format!(
                "`{}`, replaced by the last swap, is still finishing its clips; swap again once it has ended",
                r.instance.name
            )));
        }
        let config = apply_overrides(&slot.config, with).map_err(fail)?;
        // The replacement reads its configuration from the run's pipeline file; the swap
        // commits it there only once the replacement is ready (see `progress_swaps`).
        self.write_pipeline(Some(&config)).map_err(|e| fail(e.to_string()))?;
        self.slots[idx].generation += 1;
        let instance = format!("{service}@{}", self.slots[idx].generation);
        let replacement = match self.spawn(&config, &instance) {
            Ok(r) => r,
            Err(e) => {
                let _ = self.write_pipeline(None);
                return Err(fail(format!("{e:#}")));
            }
        };
        tracing::info!(%service, %instance, "swap: replacement started, waiting for it to warm up");
        self.swaps.push(PendingSwap {
            service: service.to_string(),
            replacement,
            config,
            started: Instant::now(),
            client,
        });
        Ok(())
    }

    /// Writes the run's pipeline file: the services' committed configurations, with `pending`
    /// (a swap's replacement) in place of its service's.
    fn write_pipeline(&self, pending: Option<&ServiceConfig>) -> Result<(), SupervisorError> {
        let mut pipeline = self.pipeline.clone();
        if let Some(new) = pending {
            for s in pipeline.services.iter_mut().filter(|s| s.name == new.name) {
                *s = new.clone();
            }
        }
        self.run.write_json(PIPELINE_FILE, &pipeline)?;
        Ok(())
    }

    /// Ends swap `k` without a takeover: its replacement is killed, the pipeline file gets its
    /// service's committed configuration back, and the client is told `why`.
    fn abandon_swap(&mut self, k: usize, why: String) {
        let mut swap = self.swaps.remove(k);
        swap.replacement.kill_and_reap();
        if let Err(e) = self.write_pipeline(None) {
            tracing::error!("cannot restore the run's pipeline file after a failed swap: {e}");
        }
        self.cleanup_dead_nodes();
        tracing::warn!(service = %swap.service, "swap abandoned: {why}");
        send_reply(swap.client, &Reply { ok: false, message: why });
    }

    fn progress_swaps(&mut self) {
        let mut i = 0;
        while i < self.swaps.len() {
            let swap = &mut self.swaps[i];
            let ready = self.run.file(&format!("ready/{}", swap.replacement.name)).exists();
            if let Some(status) = swap.replacement.child.try_wait().ok().flatten() {
                let why = format!(
                    "the replacement `{}` exited before it was ready ({}); `{}` keeps running",
                    swap.replacement.name,
                    describe_exit(status),
                    swap.service
                );
                self.abandon_swap(i, why);
                continue;
            }
            if !ready {
                if swap.started.elapsed() >= SWAP_TIMEOUT {
                    let why = format!(
                        "the replacement did not become ready within {SWAP_TIMEOUT:?}; `{}` keeps running",
                        swap.service
                    );
                    self.abandon_swap(i, why);
                } else {
                    i += 1;
                }
                continue;
            }
            // Make-before-break: the replacement is subscribed and warm; now the old one stops
            // after the clips it already holds.
            let swap = self.swaps.remove(i);
            for s in self.pipeline.services.iter_mut().filter(|s| s.name == swap.service) {
                *s = swap.config.clone();
            }
            if let Err(e) = self.write_pipeline(None) {
                tracing::error!("cannot write the run's pipeline file after a swap: {e}");
            }
            let slot =
                self.slots.iter_mut().find(|s| s.config.name == swap.service).expect("a swap has its slot");
            let old = slot.current.take();
            slot.config = swap.config;
            slot.status.instance = swap.replacement.name.clone();
            slot.status.pid = Some(swap.replacement.child.id());
            slot.status.history.push(swap.replacement.name.clone());
            slot.status.state = ServiceState::Running;
            // An old process that crashed during the warm-up is not restarted: this is its successor.
            slot.restart_at = None;
            let message = match &old {
                Some(o) => format!(
                    "`{}` now runs as `{}`; `{}` is stopping after its current clip",
                    swap.service, swap.replacement.name, o.name
                ),
                None => format!(
                    "`{}` now runs as `{}`; the process it replaced had already ended",
                    swap.service, swap.replacement.name
                ),
            };
            slot.current = Some(swap.replacement);
            if let Some(old) = old {
                notify_stop(&old);
                self.retirees.push(Retiree {
                    service: swap.service.clone(),
                    instance: old,
                    since: Instant::now(),
                    terminated: false,
                });
            }
            tracing::info!("{message}");
            send_reply(swap.client, &Reply { ok: true, message });
        }
    }

    /// The processes replaced by swaps: gone ones are forgotten, slow ones get SIGTERM, then
    /// SIGKILL, each after `[run].stop_timeout_ms`.
    fn progress_retirees(&mut self) {
        let rung = Duration::from_millis(self.pipeline.run.stop_timeout_ms);
        self.retirees.retain_mut(|r| {
            if let Ok(Some(status)) = r.instance.child.try_wait() {
                tracing::info!(instance = %r.instance.name, how = %describe_exit(status), "replaced instance exited");
                return false;
            }
            if r.since.elapsed() < rung {
                return true;
            }
            if r.terminated {
                tracing::warn!(instance = %r.instance.name, "did not stop on SIGTERM; sending SIGKILL");
                r.instance.kill_and_reap();
                return false;
            }
            tracing::warn!(instance = %r.instance.name, "did not stop on the stop event; sending SIGTERM");
            r.instance.signal(Signal::SIGTERM);
            (r.since, r.terminated) = (Instant::now(), true);
            true
        });
    }

    fn drain_stats(&mut self) -> Result<(), SupervisorError> {
        self.stats.drain_events()?;
        loop {
            let r = match self.stats.receive() {
                Ok(Some(r)) => r,
                Ok(None) => break,
                // One malformed sample is one lost statistic, not a reason to end the run.
                Err(e @ TransportError::BadMessage { .. }) => {
                    tracing::warn!("{e}; the sample is skipped");
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            if let Ok(doc) = serde_json::from_slice::<ServiceStats>(r.payload()) {
                // A sign of life for the hang watchdog.
                if let Some(inst) =
                    self.slots.iter_mut().filter_map(|s| s.current.as_mut()).find(|i| i.name == doc.instance)
                {
                    inst.alive.at = Instant::now();
                }
                self.latest_stats.insert(doc.instance.clone(), doc);
            }
        }
        Ok(())
    }

    /// A service every one of whose upstream services has ended can receive nothing more. It
    /// ends by itself at their end-of-stream markers; one that missed its marker (skipped while
    /// it was frozen) would wait for good, so after `[run].stop_timeout_ms` it is sent the stop
    /// event, on which it serves what is queued and ends. The event is sent again every
    /// `stop_timeout_ms`: one sent while the service still warmed up, before its control
    /// listener existed, reached no one.
    fn end_orphans(&mut self) {
        let grace = Duration::from_millis(self.pipeline.run.stop_timeout_ms);
        for i in 0..self.slots.len() {
            if self.slots[i].current.is_none() || self.upstream_live(i) {
                continue;
            }
            let slot = &mut self.slots[i];
            let inst = slot.current.as_mut().expect("checked");
            let (since, asked) = *inst.orphaned.get_or_insert((Instant::now(), None));
            if since.elapsed() >= grace && asked.is_none_or(|at| at.elapsed() >= grace) {
                if asked.is_none() {
                    tracing::info!(service = %slot.config.name, "every service it reads from has ended; asking it to finish");
                }
                notify_stop(inst);
                inst.orphaned = Some((since, Some(Instant::now())));
            }
        }
    }

    /// Follows each process in `/proc`: a running service stopped by a signal shows as
    /// suspended until it is continued. Then the hang watchdog: a service that has published no
    /// statistics and used no CPU time for `[run].hang_timeout_ms` is killed (a stopped process,
    /// or one blocked for good); reaping it then applies its restart policy. A busy service
    /// uses CPU time, an idle one publishes statistics every second.
    fn watch_processes(&mut self) {
        let timeout = Duration::from_millis(self.pipeline.run.hang_timeout_ms);
        for slot in &mut self.slots {
            let Some(inst) = &mut slot.current else { continue };
            let proc = cpu_and_state(inst.child.id());
            let suspended = matches!(proc, Some((_, 'T' | 't')));
            let name = &slot.config.name;
            match slot.status.state {
                ServiceState::Running if suspended => {
                    tracing::warn!(service = %name, instance = %inst.name, "suspended by a signal");
                    slot.status.state = ServiceState::Suspended;
                }
                ServiceState::Suspended if !suspended => {
                    tracing::info!(service = %name, instance = %inst.name, "continued");
                    slot.status.state = ServiceState::Running;
                }
                _ => {}
            }
            if timeout.is_zero() || inst.hung.is_some() {
                continue;
            }
            let ticks = proc.map(|(t, _)| t);
            if ticks != inst.alive.cpu_ticks {
                inst.alive = Liveness { at: Instant::now(), cpu_ticks: ticks };
                continue;
            }
            if inst.alive.at.elapsed() < timeout {
                continue;
            }
            let why = if suspended {
                "hung: stopped by a signal".to_string()
            } else {
                format!("hung: no statistics and no CPU time for {timeout:?}")
            };
            tracing::error!(service = %name, instance = %inst.name, %why, "killing it");
            inst.signal(Signal::SIGKILL);
            inst.hung = Some(why);
        }
    }

    /// The stop ladder: stop event, SIGTERM, SIGKILL; then every resource of the run is removed.
    /// Replaced instances still finishing their clips go down the same ladder.
    fn shutdown(&mut self) {
        let rung = Duration::from_millis(self.pipeline.run.stop_timeout_ms);
        while !self.swaps.is_empty() {
            self.abandon_swap(0, "the run is stopping".into());
        }
        for slot in &mut self.slots {
            if slot.current.is_some() {
                slot.status.state = ServiceState::Stopped;
            } else if slot.restart_at.take().is_some() {
                // Waiting out its backoff: it ended as its last process did.
                slot.status.state =
                    if slot.last_failed { ServiceState::Failed } else { ServiceState::Exited };
            }
        }
        let live = |sup: &mut Self| -> usize {
            let mut n = 0;
            for slot in sup.slots.iter_mut() {
                if let Some(inst) = &mut slot.current {
                    match inst.child.try_wait() {
                        Ok(Some(status)) => {
                            slot.status.last_exit = Some(describe_exit(status));
                            slot.status.pid = None;
                            slot.current = None;
                        }
                        _ => n += 1,
                    }
                }
            }
            sup.retirees.retain_mut(|r| !matches!(r.instance.child.try_wait(), Ok(Some(_))));
            n + sup.retirees.len()
        };
        for step in 0..3 {
            if live(self) == 0 {
                break;
            }
            let running =
                self.slots.iter().filter_map(|s| s.current.as_ref().map(|i| (s.config.name.as_str(), i)));
            let retiring = self.retirees.iter().map(|r| (r.service.as_str(), &r.instance));
            for (service, inst) in running.chain(retiring) {
                match step {
                    0 => notify_stop(inst),
                    1 => {
                        tracing::warn!(%service, instance = %inst.name, "did not stop on the stop event; sending SIGTERM");
                        inst.signal(Signal::SIGTERM);
                    }
                    _ => {
                        tracing::warn!(%service, instance = %inst.name, "did not stop on SIGTERM; sending SIGKILL");
                        inst.signal(Signal::SIGKILL);
                    }
                }
            }
            let deadline = Instant::now() + rung;
            while Instant::now() < deadline && live(self) > 0 {
                std::thread::sleep(TICK);
            }
        }
        self.cleanup_dead_nodes();
    }

    fn state(&self, running: bool) -> RunState {
        RunState {
            run_id: self.run.id.clone(),
            supervisor_pid: std::process::id(),
            running,
            interrupted: self.interrupted,
            services: self.slots.iter().map(|s| s.status.clone()).collect(),
            cleanups: self.cleanups.clone(),
            stats: self.latest_stats.clone(),
        }
    }

    fn write_state(&self, running: bool) -> Result<(), SupervisorError> {
        self.run.write_json(STATE_FILE, &self.state(running))?;
        Ok(())
    }

    /// Removes what is left of the run in shared memory and iceoryx2's management directory.
    /// Called after the supervisor's own node is gone.
    pub fn finish(mut self) -> RunDir {
        let run = self.run.clone();
        let _lock = self.lock.take();
        drop(self);
        for f in run_dir::shm_files(&run.shm_prefix()) {
            let _ = fs::remove_file(f);
        }
        let _ = fs::remove_dir_all(run.file("iox2"));
        let _ = fs::remove_file(run.file(CONTROL_SOCKET));
        run
    }
}

impl Drop for Supervisor {
    /// After a panic: no child outlives its supervisor (`run` has stopped them all otherwise).
    fn drop(&mut self) {
        let running = self.slots.iter_mut().filter_map(|s| s.current.as_mut());
        let others = self
            .retirees
            .iter_mut()
            .map(|r| &mut r.instance)
            .chain(self.swaps.iter_mut().map(|w| &mut w.replacement));
        for inst in running.chain(others) {
            if let Ok(None) = inst.child.try_wait() {
                inst.kill_and_reap();
            }
        }
    }
}

fn notify_stop(inst: &Instance) {
    if let Some(n) = &inst.notifier {
        let _ = n.notify_with_custom_event_id(EventId::new(EVENT_STOP));
    }
}

fn send_reply(mut stream: UnixStream, reply: &Reply) {
    let mut line = serde_json::to_string(reply).expect("serializable");
    line.push('\n');
    let _ = stream.write_all(line.as_bytes());
}

/// Whether a service ended because its input cannot be served (see [`EXIT_BAD_INPUT`]).
fn bad_input(status: ExitStatus) -> bool {
    status.code() == Some(i32::from(EXIT_BAD_INPUT))
}

/// `exit 0`, `exit 3`, `signal SIGKILL`.
pub fn describe_exit(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => Signal::try_from(s).map_or(format!("signal {s}"), |s| format!("signal {s:?}")),
        _ => "unknown".into(),
    }
}

fn print_log_tail(path: &Path, service: &str) {
    if let Ok(text) = fs::read_to_string(path) {
        let lines: Vec<_> = text.lines().collect();
        let tail = &lines[lines.len().saturating_sub(12)..];
        tracing::error!(%service, log = %path.display(), "failed; last lines of its log:\n{}", tail.join("\n"));
    }
}

/// Applies `key = value` overrides (TOML, `;`-separated or newline-separated) to a service.
pub fn apply_overrides(config: &ServiceConfig, with: &str) -> Result<ServiceConfig, String> {
    let text = with.replace(';', "\n");
    let table: toml::Table = toml::from_str(&text)
        .map_err(|e| format!("`--with` is not TOML `key = value` pairs: {}", e.message()))?;
    let mut c = config.clone();
    for (k, v) in table {
        let s = || v.as_str().map(str::to_string).ok_or_else(|| format!("`{k}` expects a string"));
        match k.as_str() {
            "checkpoint" => c.checkpoint = Some(PathBuf::from(s()?)),
            "binary" => c.binary = Some(PathBuf::from(s()?)),
            "device" => c.device = s()?,
            "steps" => {
                c.steps =
                    v.as_integer().filter(|n| (1..=1000).contains(n)).ok_or("`steps` expects 1 to 1000")?
                        as u32
            }
            "sampler" => {
                c.sampler = shared_types::pipeline::SamplerKind::from_name(&s()?)
                    .ok_or("`sampler` expects ddpm, ddim or dpm++2m")?
            }
            other => {
                return Err(format!(
                    "`{other}` cannot be changed by a swap; expected checkpoint, binary, device, steps or sampler"
                ));
            }
        }
    }
    Ok(c)
}

/// Sends `request` to the supervisor of `run` and waits for its reply.
pub fn request(run: &RunDir, request: &Request, timeout: Duration) -> Result<Reply, SupervisorError> {
    let path = run.file(CONTROL_SOCKET);
    let err = |e| SupervisorError::Socket(path.clone(), e);
    let mut stream = UnixStream::connect(&path).map_err(err)?;
    stream.set_read_timeout(Some(timeout)).map_err(err)?;
    let mut line = serde_json::to_string(request).expect("serializable");
    line.push('\n');
    stream.write_all(line.as_bytes()).map_err(err)?;
    let mut answer = String::new();
    BufReader::new(stream).read_line(&mut answer).map_err(err)?;
    serde_json::from_str(&answer).map_err(|e| err(std::io::Error::new(std::io::ErrorKind::InvalidData, e)))
}
