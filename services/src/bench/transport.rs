//! `mmsim bench transport`: the one-way hop between two processes, mmsim's iceoryx2 topics side
//! by side with a Unix domain socket carrying the same payloads.
//!
//! Latency: paced at about 1 kHz so nothing queues; measured from the publisher's `send` of an
//! already-written sample to the subscriber holding it, woken through the event service (or, in
//! spin mode, polling). The socket's hop necessarily includes the copy through the kernel.
//! Throughput: unpaced, and the receiver reads every byte (a checksum).

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, bail};
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use shared_types::{DType, TensorHeader};

use crate::cli::{BenchTransportArgs, TransportPeerArgs};
use crate::plan::{TopicPlan, TopicSpec};
use crate::run_dir::{PLAN_FILE, RunDir};
use crate::service::{Ipc, quantiles};
use crate::transport::{TensorPublisher, TensorSubscriber, now_ns};

const SIZES: [usize; 4] = [1 << 10, 64 << 10, 1 << 20, 4 << 20];
const PAYLOAD: &str = "bench/payload";
const REPLY: &str = "bench/reply";
const PACE: Duration = Duration::from_micros(1000);

// Phase codes carried in the header's `flags`.
const LATENCY: u32 = 1 << 8;
const THROUGHPUT: u32 = 2 << 8;
const SPIN: u32 = 1 << 12;
const END: u32 = 1 << 13;
const QUIT: u32 = 1 << 14;

/// One row of the benchmark.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub transport: String,
    pub receive: String,
    pub bytes: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub msgs_per_s: f64,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct PeerReport {
    hops_ns: Vec<u64>,
    count: u64,
    checksum: u64,
    first_ns: u64,
    last_ns: u64,
}

fn plan() -> TopicPlan {
    let spec = |name: &str, max: usize, consumer: &str| TopicSpec {
        name: name.to_string(),
        dtype: DType::U8,
        max_elements: max,
        max_publishers: 1,
        max_subscribers: 2,
        buffer: 8,
        consumers: vec![consumer.to_string()],
    };
    let mut plan = TopicPlan::default();
    plan.topics.insert(PAYLOAD.into(), spec(PAYLOAD, *SIZES.last().unwrap(), "peer"));
    plan.topics.insert(REPLY.into(), spec(REPLY, 1 << 20, "bench"));
    plan
}

fn checksum(bytes: &[u8]) -> u64 {
    // Reads every byte; 8 at a time so the receiver is not the bottleneck it would be byte-wise.
    let mut chunks = bytes.chunks_exact(8);
    let mut sum = 0u64;
    for c in &mut chunks {
        sum = sum.wrapping_add(u64::from_le_bytes(c.try_into().unwrap()));
    }
    chunks.remainder().iter().fold(sum, |s, b| s.wrapping_add(*b as u64))
}

pub fn run(args: BenchTransportArgs) -> Result<ExitCode> {
    let base = std::env::temp_dir().join(format!("mmsim-bench-{}", std::process::id()));
    let run = RunDir::create(&base)?;
    run.write_json(PLAN_FILE, &plan())?;
    let socket_path = run.file("bench.sock");
    let listener = UnixListener::bind(&socket_path).context("cannot bind the benchmark socket")?;
    let result = {
        let plan = plan();
        let cfg = run.iceoryx_config()?;
        let node = NodeBuilder::new()
            .name(&NodeName::new("bench").expect("valid"))
            .config(&cfg)
            .create::<Ipc>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let publisher =
            TensorPublisher::<u8>::open(&node, plan.get(PAYLOAD).unwrap(), Duration::from_secs(30))?;
        let replies = TensorSubscriber::<u8>::open(&node, plan.get(REPLY).unwrap(), Some(0))?;
        let bare = BarePublisher::open(&node)?;
        let mut peer = spawn_peer(&run, &socket_path)?;
        let result = measure(publisher, &replies, &bare, &listener, &args);
        let _ = peer.wait();
        result
    };
    let _ = std::fs::remove_dir_all(&base);
    let rows = result?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("| transport | receive | bytes | p50 µs | p99 µs | p99.9 µs | msgs/s | GiB/s |");
        println!("|---|---|---|---|---|---|---|---|");
        for r in &rows {
            println!(
                "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.2} |",
                r.transport,
                r.receive,
                r.bytes,
                r.p50_us,
                r.p99_us,
                r.p999_us,
                r.msgs_per_s,
                r.msgs_per_s * r.bytes as f64 / (1u64 << 30) as f64
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn spawn_peer(run: &RunDir, socket: &std::path::Path) -> Result<std::process::Child> {
    Command::new(std::env::current_exe()?)
        .args(["bench", "transport-peer", "--run-dir"])
        .arg(&run.path)
        .arg("--socket")
        .arg(socket)
        .stdin(Stdio::null())
        .spawn()
        .context("cannot start the benchmark peer")
}

/// The header of the bare iceoryx2 baseline: the send timestamp and the phase flags.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("mmsim.BenchHeader")]
#[repr(C)]
struct BareHeader {
    sent_ns: u64,
    flags: u32,
}

const BARE: &str = "mmsim/bench/bare";

/// iceoryx2 as its own examples use it (slice payload, user header, event notify), with none of
/// mmsim's layers: the baseline mmsim's overhead is read against.
struct BarePublisher {
    port: iceoryx2::port::publisher::Publisher<Ipc, [u8], BareHeader>,
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
}

impl BarePublisher {
    fn open(node: &iceoryx2::node::Node<Ipc>) -> Result<Self> {
        let (pubsub, event) = bare_services(node)?;
        let port = pubsub
            .publisher_builder()
            .initial_max_slice_len(*SIZES.last().unwrap())
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|x| bare_error(&x))?;
        let notifier = event.notifier_builder().create().map_err(|x| bare_error(&x))?;
        Ok(Self { port, notifier })
    }

    fn send(&self, n: usize, flags: u32, seq: u64) -> Result<()> {
        let sample = self.port.loan_slice_uninit(n).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mut sample = sample.write_from_fn(|k| (k as u64 ^ seq) as u8);
        *sample.user_header_mut() = BareHeader { sent_ns: now_ns(), flags };
        sample.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        self.notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok(())
    }
}

fn summarize(
    transport: &str,
    receive: &str,
    bytes: usize,
    lat: &PeerReport,
    thr: &PeerReport,
    first_send: u64,
) -> Row {
    let [p50_us, p99_us, p999_us] =
        quantiles(lat.hops_ns.iter().map(|&ns| ns as f64 / 1e3), [0.5, 0.99, 0.999]);
    let secs = (thr.last_ns.saturating_sub(first_send)) as f64 / 1e9;
    Row {
        transport: transport.into(),
        receive: receive.into(),
        bytes,
        p50_us,
        p99_us,
        p999_us,
        msgs_per_s: if secs > 0.0 { thr.count as f64 / secs } else { 0.0 },
    }
}

fn measure(
    mut publisher: TensorPublisher<u8>,
    replies: &TensorSubscriber<u8>,
    bare: &BarePublisher,
    listener: &UnixListener,
    args: &BenchTransportArgs,
) -> Result<Vec<Row>> {
    let missing = publisher.wait_for_consumers(Duration::from_secs(30), &mut || false)?;
    if !missing.is_empty() {
        bail!("the benchmark peer did not attach");
    }
    let reply = |replies: &TensorSubscriber<u8>| -> Result<PeerReport> {
        let r = replies
            .receive_timeout(Duration::from_secs(120))?
            .context("the benchmark peer did not answer")?;
        Ok(serde_json::from_slice(r.payload())?)
    };
    let send = |p: &mut TensorPublisher<u8>, n: usize, flags: u32, seq: u64| -> Result<()> {
        let mut h = TensorHeader::new(seq, DType::U8, &[n]);
        h.flags = flags;
        let written = p.loan(n)?.write_with(|k| (k as u64 ^ seq) as u8);
        written.send(h)?;
        Ok(())
    };

    let mut rows = Vec::new();
    let modes: &[u32] = if args.spin { &[0, SPIN] } else { &[0] };
    for &mode in modes {
        for &size in &SIZES {
            for i in 0..args.samples {
                send(&mut publisher, size, LATENCY | mode, i as u64)?;
                std::thread::sleep(PACE);
            }
            send(&mut publisher, 1, LATENCY | mode | END, 0)?;
            let lat = reply(replies)?;
            let first = now_ns();
            for i in 0..args.messages {
                send(&mut publisher, size, THROUGHPUT | mode, i as u64)?;
            }
            send(&mut publisher, 1, THROUGHPUT | mode | END, 0)?;
            let thr = reply(replies)?;
            let receive = if mode == SPIN { "spin-then-block" } else { "waitset" };
            rows.push(summarize("iceoryx2", receive, size, &lat, &thr, first));
            tracing::info!(size, receive, "iceoryx2 measured");
        }
    }
    send(&mut publisher, 1, QUIT, 0)?;
    // The peer attaches to the bare service, then says so.
    reply(replies)?;
    for &size in &SIZES {
        for i in 0..args.samples {
            bare.send(size, LATENCY, i as u64)?;
            std::thread::sleep(PACE);
        }
        bare.send(1, LATENCY | END, 0)?;
        let lat = reply(replies)?;
        let first = now_ns();
        for i in 0..args.messages {
            bare.send(size, THROUGHPUT, i as u64)?;
        }
        bare.send(1, THROUGHPUT | END, 0)?;
        let thr = reply(replies)?;
        rows.push(summarize("iceoryx2-bare", "waitset", size, &lat, &thr, first));
        tracing::info!(size, "bare iceoryx2 measured");
    }
    bare.send(1, QUIT, 0)?;

    let (mut stream, _) = listener.accept().context("the benchmark peer did not connect to the socket")?;
    let mut answers = BufReader::new(stream.try_clone()?);
    let mut buf = Vec::new();
    for &size in &SIZES {
        let payload: Vec<u8> = (0..size).map(|k| k as u8).collect();
        let mut frame = |stream: &mut UnixStream, flags: u32, body: &[u8]| -> Result<()> {
            buf.clear();
            buf.extend_from_slice(&now_ns().to_le_bytes());
            buf.extend_from_slice(&(body.len() as u64).to_le_bytes());
            buf.extend_from_slice(&flags.to_le_bytes());
            buf.extend_from_slice(body);
            stream.write_all(&buf)?;
            Ok(())
        };
        for _ in 0..args.samples {
            frame(&mut stream, LATENCY, &payload)?;
            std::thread::sleep(PACE);
        }
        frame(&mut stream, LATENCY | END, &[0])?;
        let mut line = String::new();
        answers.read_line(&mut line)?;
        let lat: PeerReport = serde_json::from_str(&line)?;
        let first = now_ns();
        for _ in 0..args.messages {
            frame(&mut stream, THROUGHPUT, &payload)?;
        }
        frame(&mut stream, THROUGHPUT | END, &[0])?;
        line.clear();
        answers.read_line(&mut line)?;
        let thr: PeerReport = serde_json::from_str(&line)?;
        rows.push(summarize("unix-socket", "blocking read", size, &lat, &thr, first));
        tracing::info!(size, "unix socket measured");
    }
    frame_quit(&mut stream)?;
    Ok(rows)
}

fn bare_error(e: &dyn std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("bare iceoryx2: {e:?}")
}

type BarePubSub = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], BareHeader>;
type BareEvent = iceoryx2::service::port_factory::event::PortFactory<Ipc>;

/// The bare baseline's publish-subscribe service and its event service, opened or created.
fn bare_services(node: &iceoryx2::node::Node<Ipc>) -> Result<(BarePubSub, BareEvent)> {
    let name = ServiceName::new(BARE).map_err(|x| bare_error(&x))?;
    let pubsub = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<BareHeader>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(8)
        .open_or_create()
        .map_err(|x| bare_error(&x))?;
    let event = node.service_builder(&name).event().open_or_create().map_err(|x| bare_error(&x))?;
    Ok((pubsub, event))
}

/// The receiving side of the bare iceoryx2 baseline.
fn bare_peer(node: &iceoryx2::node::Node<Ipc>, replies: &mut TensorPublisher<u8>) -> Result<()> {
    use iceoryx2::port::update_connections::UpdateConnections;
    let e = bare_error;
    let (pubsub, event) = bare_services(node)?;
    let sub = pubsub.subscriber_builder().create().map_err(|x| e(&x))?;
    let listener = event.listener_builder().create().map_err(|x| e(&x))?;
    sub.update_connections().map_err(|x| e(&x))?;
    let reply = |replies: &mut TensorPublisher<u8>, r: &PeerReport| -> Result<()> {
        let bytes = serde_json::to_vec(r)?;
        replies.publish(TensorHeader::new(0, DType::U8, &[bytes.len()]), &bytes)?;
        Ok(())
    };
    reply(replies, &PeerReport::default())?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|x| e(&x))?;
    let _guard = waitset.attach_notification(&listener).map_err(|x| e(&x))?;
    let mut report = PeerReport::default();
    loop {
        let Some(s) = sub.receive().map_err(|x| e(&x))? else {
            listener.try_wait(|_| {}).map_err(|x| e(&x))?;
            if sub.has_samples().unwrap_or(false) {
                continue;
            }
            waitset
                .wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Continue,
                    Duration::from_secs(120),
                )
                .map_err(|x| e(&x))?;
            continue;
        };
        let now = now_ns();
        let h = *s.user_header();
        if h.flags & QUIT != 0 {
            return Ok(());
        }
        if h.flags & END != 0 {
            reply(replies, &report)?;
            report = PeerReport::default();
        } else if h.flags & LATENCY != 0 {
            report.hops_ns.push(now.saturating_sub(h.sent_ns));
        } else {
            report.checksum = report.checksum.wrapping_add(checksum(s.payload()));
            report.count += 1;
            report.last_ns = now_ns();
        }
    }
}

fn frame_quit(stream: &mut UnixStream) -> Result<()> {
    let mut b = Vec::new();
    b.extend_from_slice(&now_ns().to_le_bytes());
    b.extend_from_slice(&1u64.to_le_bytes());
    b.extend_from_slice(&QUIT.to_le_bytes());
    b.push(0);
    stream.write_all(&b)?;
    Ok(())
}

/// The receiving process.
pub fn peer(args: TransportPeerArgs) -> Result<ExitCode> {
    let run = RunDir::open(&args.run_dir)?;
    let plan = run.plan()?;
    let cfg = run.iceoryx_config()?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("peer").expect("valid"))
        .config(&cfg)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let sub = TensorSubscriber::<u8>::open(&node, plan.get(PAYLOAD).unwrap(), Some(0))?;
    // The benchmark's reply subscriber exists before this process starts, so no handshake.
    let mut replies = TensorPublisher::<u8>::open(&node, plan.get(REPLY).unwrap(), Duration::from_secs(30))?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _guard = waitset.attach_notification(sub.listener()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    // Blocks in the WaitSet (epoll on the listener) until a sample is there.
    let blocking_receive = || -> Result<Option<crate::transport::Received<u8>>> {
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            if let Some(r) = sub.receive()? {
                return Ok(Some(r));
            }
            // Nothing waiting: consume the notifications, look once more, then sleep.
            sub.drain_events()?;
            if let Some(r) = sub.receive()? {
                return Ok(Some(r));
            }
            if Instant::now() > deadline {
                return Ok(None);
            }
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::from_secs(1))
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        }
    };

    let mut report = PeerReport::default();
    let mut spin = false;
    loop {
        let r = if spin {
            // Poll for a while (a free core turns the hop into a cache transfer), then block.
            let start = Instant::now();
            loop {
                if let Some(r) = sub.receive()? {
                    break Some(r);
                }
                if start.elapsed() > Duration::from_millis(5) {
                    break blocking_receive()?;
                }
                std::hint::spin_loop();
            }
        } else {
            blocking_receive()?
        };
        let Some(r) = r else { bail!("the benchmark stopped sending") };
        let h = *r.header();
        if h.flags & QUIT != 0 {
            break;
        }
        spin = h.flags & SPIN != 0;
        if h.flags & END != 0 {
            let bytes = serde_json::to_vec(&report)?;
            replies.publish(TensorHeader::new(0, DType::U8, &[bytes.len()]), &bytes)?;
            report = PeerReport::default();
            continue;
        }
        if h.flags & LATENCY != 0 {
            report.hops_ns.push(r.hop_ns());
        } else {
            report.checksum = report.checksum.wrapping_add(checksum(r.payload()));
            report.count += 1;
            if report.first_ns == 0 {
                report.first_ns = r.received_ns;
            }
            report.last_ns = now_ns();
        }
    }

    bare_peer(&node, &mut replies)?;

    let stream = UnixStream::connect(&args.socket).context("cannot connect to the benchmark socket")?;
    let mut reader = BufReader::with_capacity(1 << 20, stream.try_clone()?);
    let mut writer = stream;
    let mut report = PeerReport::default();
    let mut head = [0u8; 20];
    let mut body = Vec::new();
    loop {
        reader.read_exact(&mut head)?;
        let sent = u64::from_le_bytes(head[0..8].try_into().unwrap());
        let len = u64::from_le_bytes(head[8..16].try_into().unwrap()) as usize;
        let flags = u32::from_le_bytes(head[16..20].try_into().unwrap());
        body.resize(len, 0);
        reader.read_exact(&mut body)?;
        let now = now_ns();
        if flags & QUIT != 0 {
            break;
        }
        if flags & END != 0 {
            let mut line = serde_json::to_string(&report)?;
            line.push('\n');
            writer.write_all(line.as_bytes())?;
            report = PeerReport::default();
            continue;
        }
        if flags & LATENCY != 0 {
            report.hops_ns.push(now.saturating_sub(sent));
        } else {
            report.checksum = report.checksum.wrapping_add(checksum(&body));
            report.count += 1;
            report.last_ns = now_ns();
        }
    }
    Ok(ExitCode::SUCCESS)
}
