//! Diagnostic services: a source of tensors with known content, a relay, and a sink that checks
//! what arrived. They exercise the runtime (transport, supervisor, restarts) with no model.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use shared_types::header::FLAG_END_OF_STREAM;
use shared_types::{Element, Stage, TensorHeader};

use super::{Context, Flow, Handler, Inputs, Outputs, ServiceError, serve};
use crate::transport::{AnyPublisher, AnySubscriber, Received, TensorPublisher, TensorSubscriber, now_ns};

/// The value of element `k` of message `n`; the sink recomputes it.
pub trait Pattern: Element + PartialEq {
    fn pattern(n: u64, k: usize) -> Self;
}

impl Pattern for f32 {
    fn pattern(n: u64, k: usize) -> Self {
        ((n as usize * 7919 + k * 31) % 10_007) as f32 * 0.25 - 1000.0
    }
}
impl Pattern for u8 {
    fn pattern(n: u64, k: usize) -> Self {
        (n as usize + k * 3) as u8
    }
}
impl Pattern for i32 {
    fn pattern(n: u64, k: usize) -> Self {
        (n as i32).wrapping_mul(1_000_003) ^ (k as i32)
    }
}

fn send_pattern<T: Pattern>(
    p: &mut TensorPublisher<T>,
    n: u64,
    shape: &[usize],
    flags: u32,
) -> Result<(), ServiceError> {
    let len: usize = shape.iter().product();
    let mut header = TensorHeader::new(n, T::DTYPE, shape);
    header.flags = flags;
    header.stamp_started(Stage::Ingest, now_ns());
    let loan = p.loan(len)?;
    let written = loan.write_with(|k| T::pattern(n, k));
    header.stamp_finished(Stage::Ingest, now_ns());
    written.send(header)?;
    Ok(())
}

/// `pattern-source`: sends `count` messages on every output, message `n` shaped
/// `shapes[n % len]`, then one end-of-stream message.
pub fn run_source(ctx: &Context) -> Result<(), ServiceError> {
    let (inputs, mut outputs) = ctx.ports()?;
    ctx.mark_ready()?;
    outputs.handshake(&inputs, &ctx.node)?;
    let cfg = &ctx.config;
    let interval = Duration::from_millis(cfg.interval_ms);
    let start = Instant::now();
    for n in 0..cfg.count {
        if inputs.stop_requested() {
            return Ok(());
        }
        let shape = &cfg.shapes[(n as usize) % cfg.shapes.len()];
        for o in 0..outputs.pubs.len() {
            match &mut outputs.pubs[o] {
                AnyPublisher::U8(p) => send_pattern(p, n, shape, 0)?,
                AnyPublisher::I32(p) => send_pattern(p, n, shape, 0)?,
                AnyPublisher::F32(p) => send_pattern(p, n, shape, 0)?,
            }
            outputs.note_sent(o);
        }
        outputs.publish_stats_when_due(&inputs)?;
        if !interval.is_zero() {
            // Pace against the start so the rate does not drift; SIGINT or SIGTERM ends the
            // wait, the stop event is read before each message.
            let due = start + interval * (n as u32 + 1);
            if ctx.node.wait(due.saturating_duration_since(Instant::now())).is_err() {
                return Ok(());
            }
        }
    }
    for o in 0..outputs.pubs.len() {
        let eos = [1usize];
        match &mut outputs.pubs[o] {
            AnyPublisher::U8(p) => send_pattern(p, cfg.count, &eos, FLAG_END_OF_STREAM)?,
            AnyPublisher::I32(p) => send_pattern(p, cfg.count, &eos, FLAG_END_OF_STREAM)?,
            AnyPublisher::F32(p) => send_pattern(p, cfg.count, &eos, FLAG_END_OF_STREAM)?,
        }
    }
    outputs.publish_final_stats(&inputs);
    tracing::info!(count = cfg.count, "pattern source done");
    Ok(())
}

/// `relay`: forwards every message of input `i` to output `i`, header included.
pub fn run_relay(ctx: &Context) -> Result<(), ServiceError> {
    let (inputs, mut outputs) = ctx.ports()?;
    outputs.handshake(&inputs, &ctx.node)?;
    ctx.mark_ready()?;
    let mut relay = Relay { ended: vec![false; inputs.subs.len()] };
    serve(&inputs, &mut outputs, &mut relay)
}

/// Forwards until every input has ended its stream.
struct Relay {
    ended: Vec<bool>,
}

/// Forwards what is waiting; returns how many messages and whether the stream ended.
fn forward<T: Element>(
    inputs: &Inputs,
    sub: &TensorSubscriber<T>,
    publisher: &mut TensorPublisher<T>,
) -> Result<(usize, bool), ServiceError> {
    let (mut n, mut ended) = (0, false);
    while let Some(r) = sub.receive()? {
        inputs.note(&r, sub.topic());
        publisher.publish(*r.header(), r.payload())?;
        ended |= r.header().is_end_of_stream();
        n += 1;
    }
    Ok((n, ended))
}

impl Handler for Relay {
    fn on_input(&mut self, inputs: &Inputs, outputs: &mut Outputs, i: usize) -> Result<Flow, ServiceError> {
        let (n, ended) = match (&inputs.subs[i], &mut outputs.pubs[i]) {
            (AnySubscriber::U8(s), AnyPublisher::U8(p)) => forward(inputs, s, p)?,
            (AnySubscriber::I32(s), AnyPublisher::I32(p)) => forward(inputs, s, p)?,
            (AnySubscriber::F32(s), AnyPublisher::F32(p)) => forward(inputs, s, p)?,
            (s, p) => {
                return Err(ServiceError::Failed(format!(
                    "relay input `{}` and output `{}` carry different element types",
                    s.topic(),
                    p.topic()
                )));
            }
        };
        for _ in 0..n {
            outputs.note_sent(i);
        }
        self.ended[i] |= ended;
        Ok(if self.ended.iter().all(|e| *e) { Flow::Stop } else { Flow::Continue })
    }
}

/// What a pattern sink saw on one input.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SinkTopicReport {
    pub dtype: String,
    pub received: u64,
    pub intact: u64,
    pub corrupt: u64,
    pub clip_ids: Vec<u64>,
    pub shapes: Vec<Vec<usize>>,
    /// Largest gap between a header's ingest stamp and its arrival, in µs.
    pub max_age_us: f64,
    pub end_of_stream: bool,
}

/// The sink's report file, `sink-<name>.json` in the run directory.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SinkReport {
    pub topics: BTreeMap<String, SinkTopicReport>,
}

/// `pattern-sink`: checks every element of every message against the pattern and writes
/// `sink-<name>.json`; ends once every input has sent end-of-stream.
pub fn run_sink(ctx: &Context) -> Result<(), ServiceError> {
    let (inputs, mut outputs) = ctx.ports()?;
    ctx.mark_ready()?;
    let mut sink = Sink { ctx, report: SinkReport::default(), last_write: Instant::now() };
    let result = serve(&inputs, &mut outputs, &mut sink);
    sink.write()?;
    result
}

struct Sink<'c> {
    ctx: &'c Context,
    report: SinkReport,
    last_write: Instant,
}

impl Sink<'_> {
    fn write(&self) -> Result<(), ServiceError> {
        self.ctx.run.write_json(&format!("sink-{}.json", self.ctx.config.name), &self.report)?;
        Ok(())
    }

    fn check<T: Pattern>(&mut self, inputs: &Inputs, sub: &TensorSubscriber<T>) -> Result<(), ServiceError> {
        while let Some(r) = sub.receive()? {
            inputs.note(&r, sub.topic());
            let entry = self.report.topics.entry(sub.topic().to_string()).or_default();
            entry.dtype = T::DTYPE.name().to_string();
            record(entry, &r);
        }
        Ok(())
    }
}

fn record<T: Pattern>(entry: &mut SinkTopicReport, r: &Received<T>) {
    let h = r.header();
    if h.is_end_of_stream() {
        entry.end_of_stream = true;
        return;
    }
    entry.received += 1;
    let n = h.clip_id;
    let ok = r.payload().iter().enumerate().all(|(k, v)| *v == T::pattern(n, k));
    if ok {
        entry.intact += 1;
    } else {
        entry.corrupt += 1;
    }
    entry.clip_ids.push(n);
    let shape = h.shape();
    if !entry.shapes.contains(&shape) {
        entry.shapes.push(shape);
    }
    let started = h.started_ns[Stage::Ingest as usize];
    if started > 0 {
        let age = r.received_ns.saturating_sub(started) as f64 / 1e3;
        entry.max_age_us = entry.max_age_us.max(age);
    }
}

impl Handler for Sink<'_> {
    fn on_input(&mut self, inputs: &Inputs, _outputs: &mut Outputs, i: usize) -> Result<Flow, ServiceError> {
        match &inputs.subs[i] {
            AnySubscriber::U8(s) => self.check(inputs, s)?,
            AnySubscriber::I32(s) => self.check(inputs, s)?,
            AnySubscriber::F32(s) => self.check(inputs, s)?,
        }
        if self.last_write.elapsed() > Duration::from_millis(200) {
            self.write()?;
            self.last_write = Instant::now();
        }
        let done = inputs.subs.len() == self.report.topics.len()
            && self.report.topics.values().all(|t| t.end_of_stream);
        Ok(if done { Flow::Stop } else { Flow::Continue })
    }
}
