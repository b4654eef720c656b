//! The service processes. Each file is one service with one `run` loop; `mmsim service <kind>`
//! only builds its [`Context`] and ports, then calls it.
//!
//! A service waits in one iceoryx2 WaitSet on its inputs' listeners, its control listener (the
//! supervisor's stop event) and a statistics tick; it never spins.

pub mod encoder;
pub mod fusion;
pub mod ingest;
pub mod pattern;
pub mod recorder;
pub mod sampler;
pub mod scorer;
pub mod waiting;

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use shared_types::pipeline::{Pipeline, ServiceConfig};
use shared_types::topic::TopicKind;
use shared_types::{TensorHeader, topic};

use crate::plan::TopicPlan;
use crate::run_dir::RunDir;
use crate::transport::{AnyPublisher, AnySubscriber, Received, TensorPublisher, TransportError};
use shared_types::Element;

pub type Ipc = ipc::Service;

/// Event id of the supervisor's "stop now" request.
pub const EVENT_STOP: usize = 1;
/// How often a service publishes its statistics.
pub const STATS_INTERVAL: Duration = Duration::from_secs(1);
/// How long a publisher waits at start for its planned consumers to attach.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    RunDir(#[from] crate::run_dir::RunDirError),
    #[error("service `{0}` is not declared in the run's pipeline")]
    Unknown(String),
    #[error("topic `{0}` is not in the run's plan")]
    Unplanned(String),
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    #[error("{0}")]
    Failed(String),
    #[error("`{topic}` clip {clip}: a tensor of shape {found:?}; expected {expected:?} ({what})")]
    Shape { topic: String, clip: u64, found: Vec<usize>, expected: Vec<usize>, what: String },
}

/// The exit status of a service whose input cannot be served (a tensor of the wrong shape): a
/// new process would meet the same stream, so the supervisor does not restart it.
pub const EXIT_BAD_INPUT: u8 = 3;

/// A received tensor must have the shape the model was built for: a recording of another
/// geometry replayed onto this pipeline, or a topic wired to the wrong service, stops here.
pub fn expect_shape(
    topic: &str,
    h: &TensorHeader,
    expected: &[usize],
    what: &str,
) -> Result<(), ServiceError> {
    if h.shape() == expected {
        return Ok(());
    }
    Err(ServiceError::Shape {
        topic: topic.to_string(),
        clip: h.clip_id,
        found: h.shape().to_vec(),
        expected: expected.to_vec(),
        what: what.to_string(),
    })
}

/// The iceoryx2 service name of a service instance's control events.
pub fn control_service_name(instance: &str) -> String {
    format!("mmsim/control/{instance}")
}

/// Everything a service process knows about its run.
pub struct Context {
    pub config: ServiceConfig,
    pub pipeline: Pipeline,
    pub plan: TopicPlan,
    pub run: RunDir,
    /// Unique per process: the service name, or `name@n` for a restarted or swapped-in one.
    pub instance: String,
    pub node: Node<Ipc>,
}

impl Context {
    pub fn load(run: RunDir, name: &str, instance: &str) -> Result<Self, ServiceError> {
        let pipeline = run.pipeline()?;
        let plan = run.plan()?;
        let config =
            pipeline.service(name).cloned().ok_or_else(|| ServiceError::Unknown(name.to_string()))?;
        let cfg = run.iceoryx_config()?;
        let node_name = NodeName::new(instance).map_err(|e| ServiceError::Iceoryx(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
            .create::<Ipc>()
            .map_err(|e| ServiceError::Iceoryx(format!("cannot create node `{instance}`: {e:?}")))?;
        Ok(Self { config, pipeline, plan, run, instance: instance.to_string(), node })
    }

    /// Tells the supervisor this instance is warm and subscribed (a swap waits for it).
    pub fn mark_ready(&self) -> Result<(), ServiceError> {
        let path = self.run.file(&format!("ready/{}", self.instance));
        std::fs::write(&path, b"").map_err(|e| crate::run_dir::RunDirError::Io(path, e))?;
        Ok(())
    }

    pub fn spec(&self, topic: &str) -> Result<&crate::plan::TopicSpec, ServiceError> {
        self.plan.get(topic).ok_or_else(|| ServiceError::Unplanned(topic.to_string()))
    }

    pub fn stall_timeout(&self) -> Duration {
        Duration::from_millis(self.pipeline.run.stall_timeout_ms)
    }

    /// Opens the control port, the statistics, the declared inputs (as planned consumer) and
    /// outputs.
    ///
    /// A service calls it once its slow setup (weights, warm-up) is done: once subscribed it
    /// must read, since a publisher that finds its buffer full for `stall_timeout_ms` skips it.
    /// (Subscribed first, a sampler warming up on a loaded machine lost 3 of 16 clips so.) Its
    /// publishers wait up to [`HANDSHAKE_TIMEOUT`] for it to subscribe.
    pub fn ports(&self) -> Result<(Inputs, Outputs), ServiceError> {
        let control = self
            .node
            .service_builder(
                &ServiceName::new(&control_service_name(&self.instance))
                    .map_err(|e| ServiceError::Iceoryx(format!("{e:?}")))?,
            )
            .event()
            .open_or_create()
            .map_err(|e| ServiceError::Iceoryx(format!("control service: {e:?}")))?;
        let control = control
            .listener_builder()
            .create()
            .map_err(|e| ServiceError::Iceoryx(format!("control listener: {e:?}")))?;
        let mut inputs =
            Inputs { subs: Vec::new(), control, stopping: Cell::new(false), stats: RefCell::new(Vec::new()) };
        let stats = TensorPublisher::<u8>::open(&self.node, self.spec(topic::STATS)?, self.stall_timeout())?;
        // iceoryx2 keeps an ended publisher's samples only for the subscribers that attached to
        // it while it lived: unattached, the supervisor lost the last statistics of a service
        // that ended between two of its ticks (a sink of a short stream, on a loaded machine).
        // Waited for before subscribing, so that no upstream waits on this service meanwhile.
        let missing =
            stats.wait_for_consumers(HANDSHAKE_TIMEOUT, &mut || inputs.stop_or_signal(&self.node))?;
        if !missing.is_empty() {
            tracing::warn!("the supervisor did not attach to the statistics in time; they may not reach it");
        }
        for t in &self.config.inputs {
            if t == topic::WILDCARD {
                for spec in self.plan.topics.values() {
                    inputs.subs.push(AnySubscriber::open(&self.node, spec, spec.slot_of(&self.config.name))?);
                }
            } else {
                let spec = self.spec(t)?;
                inputs.subs.push(AnySubscriber::open(&self.node, spec, spec.slot_of(&self.config.name))?);
            }
        }
        let mut pubs = Vec::new();
        for t in &self.config.outputs {
            pubs.push(AnyPublisher::open(&self.node, self.spec(t)?, self.stall_timeout())?);
        }
        let outputs = Outputs {
            pubs,
            stats,
            service: self.config.name.clone(),
            instance: self.instance.clone(),
            sent: vec![0; self.config.outputs.len()],
            stage_ns: VecDeque::new(),
            next_stats: Instant::now() + STATS_INTERVAL,
        };
        Ok((inputs, outputs))
    }
}

/// Rolling statistics of one input.
#[derive(Debug, Default)]
struct InputStats {
    topic: String,
    count: u64,
    recent: VecDeque<(Instant, u64)>,
}

const WINDOW: usize = 512;

/// The subscribed topics of a service, with the listeners its WaitSet watches.
pub struct Inputs {
    pub subs: Vec<AnySubscriber>,
    control: Listener<Ipc>,
    /// A stop already received (the handshake's), which a later check must still see.
    stopping: Cell<bool>,
    stats: RefCell<Vec<InputStats>>,
}

impl Inputs {
    /// Whether the supervisor has asked this service to stop (non-blocking), for services that
    /// loop on their own rather than in [`serve`].
    pub fn stop_requested(&self) -> bool {
        let mut stop = self.stopping.get();
        let _ = self.control.try_wait(|ev| stop |= ev.id.as_value() == EVENT_STOP);
        self.stopping.set(stop);
        stop
    }

    /// [`Inputs::stop_requested`], or SIGINT or SIGTERM received. The node's check consumes the
    /// signal, so it is kept as a stop for the checks after this one.
    pub fn stop_or_signal(&self, node: &Node<Ipc>) -> bool {
        if node.wait(Duration::ZERO).is_err() {
            self.stopping.set(true);
        }
        self.stop_requested()
    }

    /// Index of the input subscribed to `topic`.
    pub fn index_of(&self, topic: &str) -> Option<usize> {
        self.subs.iter().position(|s| s.topic() == topic)
    }

    /// Index of the first input whose topic is of kind `kind`.
    pub fn index_of_kind(&self, kind: TopicKind) -> Option<usize> {
        self.subs.iter().position(|s| TopicKind::of(s.topic()) == kind)
    }

    /// Records a received sample in the statistics.
    pub fn note<T: Element>(&self, r: &Received<T>, topic: &str) {
        let mut stats = self.stats.borrow_mut();
        let idx = match stats.iter().position(|s| s.topic == topic) {
            Some(i) => i,
            None => {
                stats.push(InputStats { topic: topic.to_string(), ..Default::default() });
                stats.len() - 1
            }
        };
        let s = &mut stats[idx];
        s.count += 1;
        s.recent.push_back((Instant::now(), r.hop_ns()));
        if s.recent.len() > WINDOW {
            s.recent.pop_front();
        }
    }

    fn report(&self) -> Vec<TopicStats> {
        self.stats
            .borrow()
            .iter()
            .map(|s| {
                let [hop_p50_us, hop_p99_us] =
                    quantiles(s.recent.iter().map(|(_, h)| *h as f64 / 1e3), [0.5, 0.99]);
                let horizon = Duration::from_secs(5);
                let now = Instant::now();
                let recent = s.recent.iter().filter(|(t, _)| now - *t <= horizon).count();
                TopicStats {
                    topic: s.topic.clone(),
                    count: s.count,
                    rate_hz: recent as f64 / horizon.as_secs_f64(),
                    hop_p50_us,
                    hop_p99_us,
                }
            })
            .collect()
    }
}

/// The quantiles `qs` of `values` (sorted once) by linear interpolation between order
/// statistics; 0 for none (a topic that has carried nothing yet shows no latency).
pub fn quantiles<const N: usize>(values: impl IntoIterator<Item = f64>, qs: [f64; N]) -> [f64; N] {
    let mut v: Vec<f64> = values.into_iter().collect();
    v.sort_by(f64::total_cmp);
    qs.map(|q| {
        if v.is_empty() {
            return 0.0;
        }
        let x = q * (v.len() - 1) as f64;
        let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (x - lo as f64)
    })
}

/// Statistics of one input topic, as a service reports them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TopicStats {
    pub topic: String,
    pub count: u64,
    pub rate_hz: f64,
    pub hop_p50_us: f64,
    pub hop_p99_us: f64,
}

/// One service's statistics document on `control/stats`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServiceStats {
    pub service: String,
    pub instance: String,
    pub pid: u32,
    pub inputs: Vec<TopicStats>,
    pub sent: Vec<(String, u64)>,
    /// Samples of this service's outputs that a subscriber missed because its buffer stayed
    /// full: (topic, subscriber, count).
    #[serde(default)]
    pub skipped: Vec<(String, String, u64)>,
    pub stage_p50_ms: f64,
    pub stage_p99_ms: f64,
}

/// The published topics of a service.
pub struct Outputs {
    pub pubs: Vec<AnyPublisher>,
    stats: TensorPublisher<u8>,
    service: String,
    instance: String,
    sent: Vec<u64>,
    stage_ns: VecDeque<u64>,
    /// When the statistics are next due.
    next_stats: Instant,
}

impl Outputs {
    pub fn index_of(&self, topic: &str) -> Option<usize> {
        self.pubs.iter().position(|p| p.topic() == topic)
    }

    /// Waits (bounded) until the planned consumers of every output have attached, or until the
    /// service is asked to stop (the stop event, SIGINT or SIGTERM), which `inputs` then keeps for
    /// the loop after the handshake to answer: a service stopped while its consumers start
    /// exits as on any stop, not killed at the end of the supervisor's stop ladder.
    pub fn handshake(&self, inputs: &Inputs, node: &Node<Ipc>) -> Result<(), ServiceError> {
        for p in &self.pubs {
            let missing = p.wait_for_consumers(HANDSHAKE_TIMEOUT, &mut || inputs.stop_or_signal(node))?;
            if inputs.stopping.get() {
                tracing::info!(topic = p.topic(), "asked to stop during the start-up handshake");
                return Ok(());
            }
            if !missing.is_empty() {
                tracing::warn!(
                    topic = p.topic(),
                    ?missing,
                    "planned consumers did not attach in time; sending anyway"
                );
            }
        }
        Ok(())
    }

    /// Counts a message sent on output `i` for the statistics.
    pub fn note_sent(&mut self, i: usize) {
        if let Some(n) = self.sent.get_mut(i) {
            *n += 1;
        }
    }

    /// Records how long the service worked on one message.
    pub fn note_stage(&mut self, ns: u64) {
        self.stage_ns.push_back(ns);
        if self.stage_ns.len() > WINDOW {
            self.stage_ns.pop_front();
        }
    }

    /// Publishes the statistics if [`STATS_INTERVAL`] has passed since the last time; true if it
    /// did. [`serve`] calls it on every wake-up; a service with its own loop calls it there.
    pub fn publish_stats_when_due(&mut self, inputs: &Inputs) -> Result<bool, ServiceError> {
        if Instant::now() < self.next_stats {
            return Ok(false);
        }
        self.next_stats = Instant::now() + STATS_INTERVAL;
        self.publish_stats(inputs)?;
        Ok(true)
    }

    /// Time until the statistics are due.
    fn until_stats(&self) -> Duration {
        self.next_stats.saturating_duration_since(Instant::now())
    }

    /// Publishes the statistics once more as the service ends, so the run's final table counts
    /// every message. Its work is done by then: a failure is logged, not returned.
    pub fn publish_final_stats(&mut self, inputs: &Inputs) {
        if let Err(e) = self.publish_stats(inputs) {
            tracing::warn!("the last statistics were not published: {e}");
        }
    }

    fn publish_stats(&mut self, inputs: &Inputs) -> Result<(), ServiceError> {
        let [stage_p50_ms, stage_p99_ms] =
            quantiles(self.stage_ns.iter().map(|&ns| ns as f64 / 1e6), [0.5, 0.99]);
        let doc = ServiceStats {
            service: self.service.clone(),
            instance: self.instance.clone(),
            pid: std::process::id(),
            inputs: inputs.report(),
            sent: self.pubs.iter().zip(&self.sent).map(|(p, n)| (p.topic().to_string(), *n)).collect(),
            skipped: self
                .pubs
                .iter()
                .flat_map(|p| p.skips().iter().map(|(sub, n)| (p.topic().to_string(), sub.clone(), *n)))
                .collect(),
            stage_p50_ms,
            stage_p99_ms,
        };
        let bytes = serde_json::to_vec(&doc).expect("serializable");
        let header = TensorHeader::new(0, shared_types::DType::U8, &[bytes.len()]);
        self.stats.publish(header, &bytes)?;
        Ok(())
    }
}

/// What the loop does after a handler returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// A service's reactions to what its WaitSet reports.
pub trait Handler {
    /// Samples may be waiting on input `i`.
    fn on_input(&mut self, inputs: &Inputs, outputs: &mut Outputs, i: usize) -> Result<Flow, ServiceError>;

    /// The timeout returned by [`Handler::next_timeout`] passed.
    fn on_timeout(&mut self, _inputs: &Inputs, _outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        Ok(Flow::Continue)
    }

    /// Time left until the handler's next deadline (zero once it has passed); `None` = none.
    fn next_timeout(&self) -> Option<Duration> {
        None
    }

    /// Called once a second (with the statistics).
    fn on_tick(&mut self, _inputs: &Inputs, _outputs: &mut Outputs) -> Result<(), ServiceError> {
        Ok(())
    }

    /// The service is asked to stop; a last chance to flush.
    fn on_stop(&mut self, _inputs: &Inputs, _outputs: &mut Outputs) -> Result<(), ServiceError> {
        Ok(())
    }
}

/// Runs `handler` until it stops, the supervisor sends stop, or SIGINT/SIGTERM arrive.
pub fn serve(inputs: &Inputs, outputs: &mut Outputs, handler: &mut impl Handler) -> Result<(), ServiceError> {
    let iox = |e: &dyn std::fmt::Debug| ServiceError::Iceoryx(format!("waitset: {e:?}"));
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| iox(&e))?;
    let mut guards = Vec::new();
    for s in &inputs.subs {
        guards.push(waitset.attach_notification(s.listener()).map_err(|e| iox(&e))?);
    }
    let stop_guard = waitset.attach_notification(&inputs.control).map_err(|e| iox(&e))?;
    let finish = |handler: &mut _, outputs: &mut Outputs| -> Result<(), ServiceError> {
        Handler::on_stop(handler, inputs, outputs)?;
        outputs.publish_final_stats(inputs);
        Ok(())
    };
    // Samples may have arrived before the WaitSet existed.
    for i in 0..inputs.subs.len() {
        if handler.on_input(inputs, outputs, i)? == Flow::Stop {
            return finish(handler, outputs);
        }
    }
    if inputs.stopping.get() {
        return finish(handler, outputs);
    }
    loop {
        // The statistics tick is kept here, not as a WaitSet interval: a WaitSet reports
        // intervals only when it times out, which a busy input prevents.
        let timeout = handler.next_timeout().unwrap_or(Duration::MAX).min(outputs.until_stats());
        let mut fired = vec![false; guards.len()];
        let mut stop = false;
        let result = waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&stop_guard) {
                        let _ = inputs.control.try_wait(|ev| stop |= ev.id.as_value() == EVENT_STOP);
                    } else if let Some(i) = guards.iter().position(|g| id.has_event_from(g)) {
                        fired[i] = true;
                    }
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| iox(&e))?;
        // `Interrupt` is any signal that cut the wait short, a SIGCONT after SIGSTOP included
        // (epoll_wait fails with EINTR then, handler or not: signal(7)). SIGINT and SIGTERM are
        // answered as `TerminationRequest` by the next wait, so an interrupt is not a stop.
        if result == iceoryx2::waitset::WaitSetRunResult::TerminationRequest {
            stop = true;
        }
        if stop {
            // Finish what is already queued, so a service replaced make-before-break drops
            // nothing that reached it, then stop.
            for i in 0..inputs.subs.len() {
                handler.on_input(inputs, outputs, i)?;
            }
            return finish(handler, outputs);
        }
        // A notification can be missed: for a moment, an iceoryx2 0.10 notifier does not reach a
        // listener that joins while it notifies (about one join in six; `examples/notify_race.rs`).
        // So every wake-up, at least once a second, also serves each input that holds samples.
        let mut any = false;
        for (i, f) in fired.iter().enumerate() {
            if *f {
                inputs.subs[i].drain_events()?;
            } else if !inputs.subs[i].has_samples()? {
                continue;
            }
            any = true;
            if handler.on_input(inputs, outputs, i)? == Flow::Stop {
                return finish(handler, outputs);
            }
        }
        let ticked = outputs.publish_stats_when_due(inputs)?;
        if ticked {
            handler.on_tick(inputs, outputs)?;
        }
        let expired = handler.next_timeout().is_some_and(|t| t.is_zero());
        if (expired || (!any && !ticked && handler.next_timeout().is_some()))
            && handler.on_timeout(inputs, outputs)? == Flow::Stop
        {
            return finish(handler, outputs);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::SUPERVISOR;
    use crate::run_dir::{PIPELINE_FILE, PLAN_FILE};
    use crate::transport::TensorSubscriber;
    use iceoryx2::port::update_connections::UpdateConnections;
    use shared_types::DType;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let [p50, p0, p100, p99] = quantiles([4.0, 1.0, 3.0, 2.0, 5.0], [0.5, 0.0, 1.0, 0.99]);
        assert_eq!((p50, p0, p100), (3.0, 1.0, 5.0));
        assert!((p99 - 4.96).abs() < 1e-12);
        assert_eq!(quantiles([2.0, 1.0], [0.5]), [1.5]);
        assert_eq!(quantiles([], [0.5, 0.99]), [0.0, 0.0]);
    }

    /// Takes in `test/a` until it has three samples, or gives up at `until`.
    struct Counter {
        got: usize,
        until: Instant,
    }

    impl Handler for Counter {
        fn on_input(&mut self, inputs: &Inputs, _: &mut Outputs, i: usize) -> Result<Flow, ServiceError> {
            let AnySubscriber::U8(sub) = &inputs.subs[i] else { unreachable!("u8 only") };
            while sub.receive()?.is_some() {
                self.got += 1;
            }
            Ok(if self.got == 3 { Flow::Stop } else { Flow::Continue })
        }

        fn next_timeout(&self) -> Option<Duration> {
            Some(self.until.saturating_duration_since(Instant::now()))
        }

        fn on_timeout(&mut self, _: &Inputs, _: &mut Outputs) -> Result<Flow, ServiceError> {
            Ok(if Instant::now() >= self.until { Flow::Stop } else { Flow::Continue })
        }
    }

    #[test]
    fn samples_whose_notification_never_came_are_still_served() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let text = "[run]\n\n[[service]]\nname = \"source\"\nkind = \"pattern-source\"\noutputs = [\"test/a\"]\n\
                    dtypes = [\"u8\"]\nshapes = [[1]]\n\n[[service]]\nname = \"sink\"\nkind = \"pattern-sink\"\ninputs = [\"test/a\"]\n";
        let pipeline = shared_types::pipeline::parse("pipeline.toml", text).unwrap();
        run.write_json(PLAN_FILE, &TopicPlan::derive(&pipeline, None).unwrap()).unwrap();
        run.write_json(PIPELINE_FILE, &pipeline).unwrap();
        let ctx = Context::load(run.clone(), "sink", "sink").unwrap();
        // The supervisor's side of the statistics handshake, which `ports` waits for.
        let stats_spec = ctx.spec(topic::STATS).unwrap().clone();
        let attached = Arc::new(AtomicBool::new(false));
        let supervisor = std::thread::spawn({
            let (run, attached) = (run.clone(), attached.clone());
            move || {
                let node = NodeBuilder::new()
                    .name(&NodeName::new(SUPERVISOR).unwrap())
                    .config(&run.iceoryx_config().unwrap())
                    .create::<ipc::Service>()
                    .unwrap();
                let sub = TensorSubscriber::<u8>::open(&node, &stats_spec, Some(0)).unwrap();
                while !attached.load(Ordering::Relaxed) {
                    sub.drain_events().unwrap();
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        });
        let (inputs, mut outputs) = ctx.ports().unwrap();
        attached.store(true, Ordering::Relaxed);
        supervisor.join().unwrap();
        // A bare iceoryx2 publisher in another thread: it sends and never notifies.
        let sender = std::thread::spawn(move || {
            let node =
                NodeBuilder::new().config(&run.iceoryx_config().unwrap()).create::<ipc::Service>().unwrap();
            let name = ServiceName::new(&topic::service_name("test/a")).unwrap();
            let service = node
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .user_header::<TensorHeader>()
                .open()
                .unwrap();
            let publisher = service.publisher_builder().initial_max_slice_len(1).create().unwrap();
            // Past the first tick, by which the subscriber has attached to this publisher.
            std::thread::sleep(Duration::from_millis(1500));
            publisher.update_connections().unwrap();
            for n in 0..3 {
                let mut sample = publisher.loan_slice(1).unwrap();
                *sample.user_header_mut() = TensorHeader::new(n, DType::U8, &[1]);
                sample.send().unwrap();
            }
        });
        let mut counter = Counter { got: 0, until: Instant::now() + Duration::from_secs(6) };
        serve(&inputs, &mut outputs, &mut counter).unwrap();
        sender.join().unwrap();
        assert_eq!(counter.got, 3, "served within a tick, with no notification");
        assert!(Instant::now() < counter.until, "before the handler gave up");
    }
}
