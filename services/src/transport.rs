//! Typed tensor topics over iceoryx2 shared memory.
//!
//! A topic pairs a publish-subscribe service (a `[T]` slice plus a [`TensorHeader`]) with an
//! event service of the same name: publishers notify after each send, subscribers sleep in a
//! WaitSet and never spin. A payload is loaned in shared memory, written in place and sent; the
//! receiving process reads the very same bytes.
//!
//! Start-up handshake: iceoryx2 drops samples sent before a subscriber has attached to its new
//! connection (`../shared/reference/CRATES.md` §1.3). Each publisher therefore announces itself
//! ([`EVENT_HELLO`]) until every planned consumer has answered on its own event id
//! ([`ack_event`]), after attaching.

use std::collections::{BTreeMap, BTreeSet};
use std::mem::MaybeUninit;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::port_name::PortName;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use shared_types::{DType, Element, HeaderError, SCHEMA_VERSION, TensorHeader, topic};

use crate::plan::TopicSpec;

type Ipc = ipc::Service;

/// Event id of "new data" notifications.
pub const EVENT_DATA: usize = 0;
/// Event id a publisher sends while it waits for its consumers to attach.
pub const EVENT_HELLO: usize = 1;
const ACK_BASE: usize = 16;
/// Largest number of planned consumers a topic can have (event ids are at most 255).
pub const MAX_CONSUMERS: usize = 255 - ACK_BASE;

/// Event id with which planned consumer `slot` answers [`EVENT_HELLO`].
pub fn ack_event(slot: usize) -> usize {
    ACK_BASE + slot
}

/// Service attribute that records the wire schema of a topic.
const SCHEMA_KEY: &str = "mmsim.schema";

/// `CLOCK_MONOTONIC` in nanoseconds: the clock every header timestamp uses.
pub fn now_ns() -> u64 {
    let ts = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC)
        .expect("CLOCK_MONOTONIC is always available");
    ts.tv_sec() as u64 * 1_000_000_000 + ts.tv_nsec() as u64
}

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error(
        "topic `{topic}` was created by a process that speaks another wire schema (it needs `{SCHEMA_KEY}` = {SCHEMA_VERSION} and element type `{dtype}`); stop the other run or rebuild both from the same source"
    )]
    SchemaMismatch { topic: String, dtype: &'static str },
    #[error("cannot open topic `{topic}`: {cause}")]
    Open { topic: String, cause: String },
    #[error("cannot create a {role} on topic `{topic}`: {cause}")]
    Port { topic: String, role: &'static str, cause: String },
    #[error("a {len}-element tensor does not fit topic `{topic}`, planned for at most {max} elements")]
    TooLarge { topic: String, len: usize, max: usize },
    #[error("topic `{topic}`: {cause}")]
    Io { topic: String, cause: String },
    #[error("topic `{topic}` carried a bad message: {source}")]
    BadMessage {
        topic: String,
        #[source]
        source: HeaderError,
    },
}

fn schema_attributes() -> AttributeVerifier {
    let key = AttributeKey::try_from(SCHEMA_KEY).expect("a short key");
    let value = AttributeValue::try_from(SCHEMA_VERSION.to_string().as_str()).expect("a short value");
    AttributeVerifier::new().require(&key, &value).expect("one attribute fits")
}

fn service_name(topic: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(&topic::service_name(topic)).map_err(|e| TransportError::Open {
        topic: topic.to_string(),
        cause: format!("invalid service name: {e:?}"),
    })
}

/// The two iceoryx2 services behind one topic.
struct Topic<T: Element> {
    name: String,
    pubsub: PubSubFactory<Ipc, [T], TensorHeader>,
    event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

impl<T: Element> Topic<T> {
    fn open(node: &Node<Ipc>, spec: &TopicSpec) -> Result<Self, TransportError> {
        if spec.dtype != T::DTYPE {
            return Err(TransportError::Open {
                topic: spec.name.clone(),
                cause: format!(
                    "the plan says it carries `{}` but this port is `{}`",
                    spec.dtype.name(),
                    T::DTYPE.name()
                ),
            });
        }
        let name = service_name(&spec.name)?;
        let nodes = spec.max_publishers + spec.max_subscribers + 2;
        let pubsub = node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<TensorHeader>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(spec.buffer)
            .subscriber_max_borrowed_samples(spec.buffer.max(2))
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(nodes)
            .open_or_create_with_attributes(&schema_attributes())
            .map_err(|e| match e {
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                    iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::IncompatibleAttributes
                    | iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::IncompatibleTypes,
                ) => TransportError::SchemaMismatch {
                    topic: spec.name.clone(),
                    dtype: T::DTYPE.name(),
                },
                other => TransportError::Open {
                    topic: spec.name.clone(),
                    cause: format!("{other:?}"),
                },
            })?;
        let event = node
            .service_builder(&name)
            .event()
            .max_notifiers(nodes)
            .max_listeners(nodes)
            .max_nodes(nodes)
            .event_id_max_value(255)
            .open_or_create()
            .map_err(|e| TransportError::Open {
                topic: spec.name.clone(),
                cause: format!("event service: {e:?}"),
            })?;
        Ok(Self { name: spec.name.clone(), pubsub, event })
    }
}

/// Publishes tensors of element type `T` on one topic.
pub struct TensorPublisher<T: Element> {
    topic: Topic<T>,
    port: Publisher<Ipc, [T], TensorHeader>,
    notifier: Notifier<Ipc>,
    listener: Listener<Ipc>,
    max_elements: usize,
    consumers: usize,
    sequence: u64,
    stall_timeout: Duration,
    /// What the backpressure handler saw of the full buffers, shared with it.
    pressure: Arc<Mutex<Pressure>>,
    /// Samples skipped so far, by the name of the subscriber that missed them.
    skips: BTreeMap<String, u64>,
}

/// The subscribers whose buffers were full, as the backpressure handler records them.
#[derive(Default)]
struct Pressure {
    /// Subscribers that kept their buffer full for a whole stall timeout and have not had room
    /// at any send since: they are skipped at once while full, not waited for again.
    lagging: BTreeSet<u128>,
    /// Subscribers found full during the send in progress.
    full: BTreeSet<u128>,
    /// Of those, the ones skipped, and whether each began lagging with this sample.
    skipped: Vec<(u128, bool)>,
}

impl Pressure {
    /// The backpressure handler: wait for a full subscriber up to `stall_timeout`, once.
    fn on_full(&mut self, info: &BackpressureInfo, stall_timeout: Duration) -> BackpressureAction {
        let port = info.receiver_port_id;
        self.full.insert(port);
        if self.lagging.contains(&port) {
            self.skipped.push((port, false));
            BackpressureAction::DiscardData
        } else if info.elapsed_time >= stall_timeout {
            self.lagging.insert(port);
            self.skipped.push((port, true));
            BackpressureAction::DiscardData
        } else {
            BackpressureAction::Retry
        }
    }

    /// After a send: a lagging subscriber that had room for it is lagging no more. Returns
    /// the send's skips and the subscribers that caught up.
    fn end_send(&mut self) -> (Vec<(u128, bool)>, BTreeSet<u128>) {
        let full = std::mem::take(&mut self.full);
        let (lagging, caught_up) =
            std::mem::take(&mut self.lagging).into_iter().partition(|p| full.contains(p));
        self.lagging = lagging;
        (std::mem::take(&mut self.skipped), caught_up)
    }
}

impl<T: Element> TensorPublisher<T> {
    /// Opens the topic and a publisher sized for its worst case. A subscriber whose buffer stays
    /// full for `stall_timeout` is skipped for that sample (and logged, by its service's name),
    /// and then skipped at once at every send that finds it still full, until it has room
    /// again: a hung or dead consumer stalls the pipeline once, not once a sample (and once
    /// more at the end-of-stream marker, which every consumer is waited for).
    pub fn open(node: &Node<Ipc>, spec: &TopicSpec, stall_timeout: Duration) -> Result<Self, TransportError> {
        let topic = Topic::<T>::open(node, spec)?;
        let port_err = |role, e: &dyn std::fmt::Debug| TransportError::Port {
            topic: spec.name.clone(),
            role,
            cause: format!("{e:?}"),
        };
        let pressure = Arc::new(Mutex::new(Pressure::default()));
        let handler = pressure.clone();
        let port = topic
            .pubsub
            .publisher_builder()
            .initial_max_slice_len(spec.max_elements.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // Skips are logged after the send, where the topic's subscriber list can name them.
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                handler.lock().expect("not poisoned").on_full(info, stall_timeout)
            })
            .create()
            .map_err(|e| port_err("publisher", &e))?;
        let notifier = topic.event.notifier_builder().create().map_err(|e| port_err("notifier", &e))?;
        let listener = topic.event.listener_builder().create().map_err(|e| port_err("listener", &e))?;
        Ok(Self {
            topic,
            port,
            notifier,
            listener,
            max_elements: spec.max_elements,
            consumers: spec.consumers.len(),
            sequence: 0,
            stall_timeout,
            pressure,
            skips: BTreeMap::new(),
        })
    }

    /// How many samples each subscriber missed because its buffer stayed full, by its name.
    pub fn skips(&self) -> &BTreeMap<String, u64> {
        &self.skips
    }

    /// The name of the subscriber port `port` of this topic (its node's name), if it is listed.
    fn subscriber_name(&self, port: u128) -> Option<String> {
        let mut name = None;
        self.topic.pubsub.dynamic_config().list_subscribers(|d| {
            if d.subscriber_id.value() != port {
                return CallbackProgression::Continue;
            }
            name = Some(d.subscriber_name.as_str().to_string());
            CallbackProgression::Stop
        });
        name
    }

    /// Counts the subscribers skipped by the last send, each by the name of its node, and logs
    /// those that began lagging or caught up.
    fn report_skips(&mut self) {
        let (skipped, caught_up) = self.pressure.lock().expect("not poisoned").end_send();
        for (port, began) in skipped {
            let owner = self.subscriber_name(port).unwrap_or_else(|| "(no longer listed)".into());
            if began {
                tracing::warn!(topic = %self.topic.name, subscriber = %owner, port,
                    "a subscriber kept its buffer full for {:?}; skipping it until it has room again",
                    self.stall_timeout);
            }
            *self.skips.entry(owner).or_default() += 1;
        }
        // (One that is no longer listed has left the topic: nothing to say.)
        for (port, owner) in caught_up.into_iter().filter_map(|p| Some((p, self.subscriber_name(p)?))) {
            tracing::info!(topic = %self.topic.name, subscriber = %owner, port,
                "a lagging subscriber has room again; waiting for it as for the others");
        }
    }

    pub fn topic(&self) -> &str {
        &self.topic.name
    }

    /// Number of subscribers attached now.
    pub fn subscribers(&self) -> usize {
        self.topic.pubsub.dynamic_config().number_of_subscribers()
    }

    /// Announces this publisher until every planned consumer has attached, `timeout` passes, or
    /// `give_up` (asked every 20 ms) says to stop waiting. Returns the slots of the planned
    /// consumers that did not answer.
    pub fn wait_for_consumers(
        &self,
        timeout: Duration,
        give_up: &mut dyn FnMut() -> bool,
    ) -> Result<Vec<usize>, TransportError> {
        let mut acked = vec![false; self.consumers];
        let start = Instant::now();
        while acked.iter().any(|a| !a) && start.elapsed() < timeout && !give_up() {
            self.port.update_connections().map_err(|e| self.io(format!("{e:?}")))?;
            self.notifier
                .notify_with_custom_event_id(EventId::new(EVENT_HELLO))
                .map_err(|e| self.io(format!("{e:?}")))?;
            let answered = self.listener.timed_wait(
                |ev| {
                    let id = ev.id.as_value();
                    if id >= ACK_BASE && id - ACK_BASE < acked.len() {
                        acked[id - ACK_BASE] = true;
                    }
                },
                Duration::from_millis(20),
            );
            not_interrupted(answered).map_err(|e| self.io(format!("{e:?}")))?;
        }
        Ok(acked.iter().enumerate().filter(|(_, a)| !**a).map(|(i, _)| i).collect())
    }

    fn io(&self, cause: String) -> TransportError {
        TransportError::Io { topic: self.topic.name.clone(), cause }
    }

    /// Loans room for `len` elements in shared memory.
    pub fn loan(&mut self, len: usize) -> Result<Loan<'_, T>, TransportError> {
        if len > self.max_elements {
            return Err(TransportError::TooLarge {
                topic: self.topic.name.clone(),
                len,
                max: self.max_elements,
            });
        }
        let sample = self
            .port
            .loan_slice_uninit(len)
            .map_err(|e| self.io(format!("loan of {len} elements failed: {e:?}")))?;
        Ok(Loan { publisher: self, sample })
    }

    /// Publishes the end-of-stream marker: no clip, one element, `FLAG_END_OF_STREAM`.
    pub fn publish_end(&mut self) -> Result<(), TransportError> {
        let mut h = TensorHeader::new(u64::MAX, T::DTYPE, &[1]);
        h.flags = shared_types::header::FLAG_END_OF_STREAM;
        self.publish(h, &[T::default()])
    }

    /// Sends `data` with `header` (its dtype and shape must describe `data`).
    pub fn publish(&mut self, header: TensorHeader, data: &[T]) -> Result<(), TransportError> {
        let mut loan = self.loan(data.len())?;
        loan.payload_mut().iter_mut().zip(data).for_each(|(dst, src)| {
            dst.write(*src);
        });
        // SAFETY: every element was written by the loop above (the loan has `data.len()` elements).
        unsafe { loan.assume_init() }.send(header)
    }

    fn send_sample(
        &mut self,
        mut sample: SampleMut<Ipc, [T], TensorHeader>,
        mut header: TensorHeader,
    ) -> Result<(), TransportError> {
        header.dtype = T::DTYPE as u32;
        header.schema_version = SCHEMA_VERSION;
        header.sequence = self.sequence;
        debug_assert_eq!(header.num_elements(), sample.payload().len(), "header shape vs payload");
        header.sent_ns = now_ns();
        *sample.user_header_mut() = header;
        if header.is_end_of_stream() {
            // The marker that lets each consumer end is waited for again, lagging or not: one
            // that has caught up but still has its buffer full would otherwise never end.
            self.pressure.lock().expect("not poisoned").lagging.clear();
        }
        let sent = sample.send();
        self.report_skips();
        sent.map_err(|e| self.io(format!("send failed: {e:?}")))?;
        self.sequence += 1;
        self.notifier
            .notify_with_custom_event_id(EventId::new(EVENT_DATA))
            .map_err(|e| self.io(format!("notify failed: {e:?}")))?;
        Ok(())
    }
}

/// A payload loaned in shared memory, not yet written.
pub struct Loan<'p, T: Element> {
    publisher: &'p mut TensorPublisher<T>,
    sample: iceoryx2::sample_mut_uninit::SampleMutUninit<Ipc, [MaybeUninit<T>], TensorHeader>,
}

impl<'p, T: Element> Loan<'p, T> {
    /// The loaned elements, to be written in place.
    pub fn payload_mut(&mut self) -> &mut [MaybeUninit<T>] {
        self.sample.payload_mut()
    }

    /// Writes element `i` as `f(i)` for every element.
    pub fn write_with(self, f: impl FnMut(usize) -> T) -> Written<'p, T> {
        Written { publisher: self.publisher, sample: self.sample.write_from_fn(f) }
    }

    /// Copies `data` (of exactly the loaned length) into shared memory.
    pub fn write_slice(self, data: &[T]) -> Written<'p, T> {
        Written { publisher: self.publisher, sample: self.sample.write_from_slice(data) }
    }

    /// # Safety
    /// Every element of [`Loan::payload_mut`] must have been written.
    pub unsafe fn assume_init(self) -> Written<'p, T> {
        Written { publisher: self.publisher, sample: unsafe { self.sample.assume_init() } }
    }
}

/// A written payload, ready to send.
pub struct Written<'p, T: Element> {
    publisher: &'p mut TensorPublisher<T>,
    sample: SampleMut<Ipc, [T], TensorHeader>,
}

impl<T: Element> Written<'_, T> {
    pub fn payload(&self) -> &[T] {
        self.sample.payload()
    }

    /// Sends the sample with `header`, stamping `sent_ns` last, and wakes the subscribers.
    pub fn send(self, header: TensorHeader) -> Result<(), TransportError> {
        self.publisher.send_sample(self.sample, header)
    }
}

/// Receives tensors of element type `T` from one topic.
pub struct TensorSubscriber<T: Element> {
    topic: Topic<T>,
    port: Subscriber<Ipc, [T], TensorHeader>,
    listener: Listener<Ipc>,
    notifier: Notifier<Ipc>,
    /// Slot among the topic's planned consumers, if this subscriber is one.
    slot: Option<usize>,
}

/// A received sample: header and payload, both still in shared memory.
pub struct Received<T: Element> {
    sample: Sample<Ipc, [T], TensorHeader>,
    /// `CLOCK_MONOTONIC` when the subscriber took it.
    pub received_ns: u64,
}

impl<T: Element> Received<T> {
    pub fn header(&self) -> &TensorHeader {
        self.sample.user_header()
    }

    pub fn payload(&self) -> &[T] {
        self.sample.payload()
    }

    /// One-way hop latency: from the publisher's send to this subscriber holding the sample.
    pub fn hop_ns(&self) -> u64 {
        self.received_ns.saturating_sub(self.header().sent_ns)
    }
}

impl<T: Element> TensorSubscriber<T> {
    /// Opens the topic as the planned consumer `slot` (or as an unplanned observer with `None`).
    pub fn open(node: &Node<Ipc>, spec: &TopicSpec, slot: Option<usize>) -> Result<Self, TransportError> {
        let topic = Topic::<T>::open(node, spec)?;
        let port_err = |role, e: &dyn std::fmt::Debug| TransportError::Port {
            topic: spec.name.clone(),
            role,
            cause: format!("{e:?}"),
        };
        // Named after its node (the service instance), so a publisher can say whose buffer is full.
        let mut builder = topic.pubsub.subscriber_builder();
        if let Ok(name) = PortName::new(node.name().as_str()) {
            builder = builder.name(&name);
        }
        let port = builder.create().map_err(|e| port_err("subscriber", &e))?;
        let listener = topic.event.listener_builder().create().map_err(|e| port_err("listener", &e))?;
        let notifier = topic.event.notifier_builder().create().map_err(|e| port_err("notifier", &e))?;
        let sub = Self { topic, port, listener, notifier, slot };
        sub.acknowledge()?;
        Ok(sub)
    }

    pub fn topic(&self) -> &str {
        &self.topic.name
    }

    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Number of publishers attached now.
    pub fn publishers(&self) -> usize {
        self.topic.pubsub.dynamic_config().number_of_publishers()
    }

    /// Whether a sample is waiting, whether or not its notification arrived.
    pub fn has_samples(&self) -> Result<bool, TransportError> {
        self.port.has_samples().map_err(|e| self.io(format!("{e:?}")))
    }

    /// Attaches to every publisher present and tells them so.
    fn acknowledge(&self) -> Result<(), TransportError> {
        self.port.update_connections().map_err(|e| self.io(format!("{e:?}")))?;
        if let Some(slot) = self.slot
            && self.publishers() > 0
        {
            self.notifier
                .notify_with_custom_event_id(EventId::new(ack_event(slot)))
                .map_err(|e| self.io(format!("{e:?}")))?;
        }
        Ok(())
    }

    fn io(&self, cause: String) -> TransportError {
        TransportError::Io { topic: self.topic.name.clone(), cause }
    }

    /// Consumes the pending notifications, answering publishers that announced themselves.
    /// Call it when the WaitSet reports this subscriber's listener.
    pub fn drain_events(&self) -> Result<(), TransportError> {
        let mut hello = false;
        self.listener
            .try_wait(|ev| hello |= ev.id.as_value() == EVENT_HELLO)
            .map_err(|e| self.io(format!("{e:?}")))?;
        if hello {
            self.acknowledge()?;
        }
        Ok(())
    }

    /// Takes the next sample, if one is waiting; its header is checked against its payload.
    pub fn receive(&self) -> Result<Option<Received<T>>, TransportError> {
        let Some(sample) = self.port.receive().map_err(|e| self.io(format!("receive failed: {e:?}")))? else {
            return Ok(None);
        };
        let received_ns = now_ns();
        sample
            .user_header()
            .validate(T::DTYPE, sample.payload().len())
            .map_err(|source| TransportError::BadMessage { topic: self.topic.name.clone(), source })?;
        Ok(Some(Received { sample, received_ns }))
    }

    /// Blocks until a sample arrives or `timeout` passes (for simple single-input loops).
    pub fn receive_timeout(&self, timeout: Duration) -> Result<Option<Received<T>>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(r) = self.receive()? {
                return Ok(Some(r));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let mut hello = false;
            not_interrupted(self.listener.timed_wait(|ev| hello |= ev.id.as_value() == EVENT_HELLO, left))
                .map_err(|e| self.io(format!("{e:?}")))?;
            if hello {
                self.acknowledge()?;
            }
        }
    }
}

/// A wait cut short by a signal (a SIGTERM the service handles later, a SIGSTOP and SIGCONT)
/// woke up early, with nothing to report: the caller's loop waits again.
fn not_interrupted(r: Result<u64, ListenerWaitError>) -> Result<u64, ListenerWaitError> {
    match r {
        Err(ListenerWaitError::InterruptSignal) => Ok(0),
        r => r,
    }
}

/// The element type of a topic, chosen at run time.
pub enum AnySubscriber {
    U8(TensorSubscriber<u8>),
    I32(TensorSubscriber<i32>),
    F32(TensorSubscriber<f32>),
}

impl AnySubscriber {
    pub fn open(node: &Node<Ipc>, spec: &TopicSpec, slot: Option<usize>) -> Result<Self, TransportError> {
        Ok(match spec.dtype {
            DType::U8 => Self::U8(TensorSubscriber::open(node, spec, slot)?),
            DType::I32 => Self::I32(TensorSubscriber::open(node, spec, slot)?),
            DType::F32 => Self::F32(TensorSubscriber::open(node, spec, slot)?),
        })
    }

    pub fn listener(&self) -> &Listener<Ipc> {
        match self {
            Self::U8(s) => s.listener(),
            Self::I32(s) => s.listener(),
            Self::F32(s) => s.listener(),
        }
    }

    pub fn topic(&self) -> &str {
        match self {
            Self::U8(s) => s.topic(),
            Self::I32(s) => s.topic(),
            Self::F32(s) => s.topic(),
        }
    }

    pub fn drain_events(&self) -> Result<(), TransportError> {
        match self {
            Self::U8(s) => s.drain_events(),
            Self::I32(s) => s.drain_events(),
            Self::F32(s) => s.drain_events(),
        }
    }

    pub fn has_samples(&self) -> Result<bool, TransportError> {
        match self {
            Self::U8(s) => s.has_samples(),
            Self::I32(s) => s.has_samples(),
            Self::F32(s) => s.has_samples(),
        }
    }

    pub fn publishers(&self) -> usize {
        match self {
            Self::U8(s) => s.publishers(),
            Self::I32(s) => s.publishers(),
            Self::F32(s) => s.publishers(),
        }
    }
}

/// The element type of a topic's publisher, chosen at run time.
pub enum AnyPublisher {
    U8(TensorPublisher<u8>),
    I32(TensorPublisher<i32>),
    F32(TensorPublisher<f32>),
}

impl AnyPublisher {
    pub fn open(node: &Node<Ipc>, spec: &TopicSpec, stall_timeout: Duration) -> Result<Self, TransportError> {
        Ok(match spec.dtype {
            DType::U8 => Self::U8(TensorPublisher::open(node, spec, stall_timeout)?),
            DType::I32 => Self::I32(TensorPublisher::open(node, spec, stall_timeout)?),
            DType::F32 => Self::F32(TensorPublisher::open(node, spec, stall_timeout)?),
        })
    }

    pub fn wait_for_consumers(
        &self,
        timeout: Duration,
        give_up: &mut dyn FnMut() -> bool,
    ) -> Result<Vec<usize>, TransportError> {
        match self {
            Self::U8(p) => p.wait_for_consumers(timeout, give_up),
            Self::I32(p) => p.wait_for_consumers(timeout, give_up),
            Self::F32(p) => p.wait_for_consumers(timeout, give_up),
        }
    }

    pub fn publish_end(&mut self) -> Result<(), TransportError> {
        match self {
            Self::U8(p) => p.publish_end(),
            Self::I32(p) => p.publish_end(),
            Self::F32(p) => p.publish_end(),
        }
    }

    pub fn topic(&self) -> &str {
        match self {
            Self::U8(p) => p.topic(),
            Self::I32(p) => p.topic(),
            Self::F32(p) => p.topic(),
        }
    }

    pub fn skips(&self) -> &BTreeMap<String, u64> {
        match self {
            Self::U8(p) => p.skips(),
            Self::I32(p) => p.skips(),
            Self::F32(p) => p.skips(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run_dir::RunDir;

    fn node(run: &RunDir, name: &str) -> Node<Ipc> {
        NodeBuilder::new()
            .name(&NodeName::new(name).unwrap())
            .config(&run.iceoryx_config().unwrap())
            .create::<Ipc>()
            .unwrap()
    }

    fn spec(name: &str, dtype: DType, max: usize, consumers: &[&str]) -> TopicSpec {
        TopicSpec {
            name: name.into(),
            dtype,
            max_elements: max,
            max_publishers: 2,
            max_subscribers: 4,
            buffer: 4,
            consumers: consumers.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn a_tensor_round_trips_with_its_header() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let s = spec("test/roundtrip", DType::F32, 64, &["sub"]);
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        // The subscriber lives in its own thread, as it would in its own process.
        let (run2, s2) = (run.clone(), s.clone());
        let receiver = std::thread::spawn(move || {
            let n = node(&run2, "sub");
            let sub = TensorSubscriber::<f32>::open(&n, &s2, Some(0)).unwrap();
            let r = sub.receive_timeout(Duration::from_secs(10)).unwrap().unwrap();
            (r.payload().to_vec(), *r.header(), r.received_ns)
        });
        let n = node(&run, "pub");
        let mut publisher = TensorPublisher::<f32>::open(&n, &s, Duration::from_secs(1)).unwrap();
        assert!(publisher.wait_for_consumers(Duration::from_secs(10), &mut || false).unwrap().is_empty());
        let mut h = TensorHeader::new(42, DType::F32, &[3, 4]);
        h.modality_mask = 0b101;
        publisher.publish(h, &data).unwrap();
        let (payload, header, received_ns) = receiver.join().unwrap();
        assert_eq!(payload, data);
        assert_eq!(header.clip_id, 42);
        assert_eq!(header.shape(), vec![3, 4]);
        assert_eq!(header.modality_mask, 0b101);
        assert!(header.sent_ns > 0 && received_ns >= header.sent_ns);
    }

    /// Why every service's statistics publisher waits for the supervisor (`Context::ports`):
    /// iceoryx2 keeps an ended publisher's samples only for the subscribers that attached to it
    /// while it lived.
    #[test]
    fn an_ended_publisher_is_heard_only_by_a_subscriber_that_attached_to_it() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let s = spec("test/last-words", DType::U8, 8, &["sub"]);
        let n = node(&run, "sub");
        let sub = TensorSubscriber::<u8>::open(&n, &s, Some(0)).unwrap();
        let last_words = |clip: u64, handshake: bool| {
            let n = node(&run, &format!("pub{clip}"));
            let mut p = TensorPublisher::<u8>::open(&n, &s, Duration::from_secs(1)).unwrap();
            if handshake {
                // The subscriber's owner answers the hello on its next tick, as the supervisor does.
                let mut tick = || {
                    sub.drain_events().unwrap();
                    false
                };
                assert!(p.wait_for_consumers(Duration::from_secs(10), &mut tick).unwrap().is_empty());
            }
            p.publish(TensorHeader::new(clip, DType::U8, &[1]), &[7]).unwrap();
        };
        last_words(1, false);
        assert!(sub.receive().unwrap().is_none(), "published and gone before the subscriber looked");
        last_words(2, true);
        let r = sub.receive().unwrap().expect("the attached subscriber has the sample");
        assert_eq!((r.header().clip_id, r.payload()), (2, &[7u8][..]));
    }

    #[test]
    fn a_payload_larger_than_planned_is_refused() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let n = node(&run, "t");
        let mut p =
            TensorPublisher::<u8>::open(&n, &spec("test/small", DType::U8, 8, &[]), Duration::from_secs(1))
                .unwrap();
        let err = p.publish(TensorHeader::new(0, DType::U8, &[9]), &[0; 9]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "a 9-element tensor does not fit topic `test/small`, planned for at most 8 elements"
        );
    }

    #[test]
    fn opening_a_topic_of_another_element_type_is_a_schema_error() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let n = node(&run, "t");
        let _f =
            TensorPublisher::<f32>::open(&n, &spec("test/typed", DType::F32, 8, &[]), Duration::from_secs(1))
                .unwrap();
        let err =
            TensorSubscriber::<u8>::open(&n, &spec("test/typed", DType::U8, 8, &[]), None).err().unwrap();
        assert!(matches!(err, TransportError::SchemaMismatch { .. }), "{err}");
        assert!(err.to_string().contains("another wire schema"), "{err}");
    }

    #[test]
    fn opening_a_topic_of_another_schema_version_is_a_schema_error() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let n = node(&run, "t");
        // A writer of a future schema creates the topic with its own version attribute.
        let key = AttributeKey::try_from(SCHEMA_KEY).unwrap();
        let value = AttributeValue::try_from("999").unwrap();
        let _other = n
            .service_builder(&service_name("test/versioned").unwrap())
            .publish_subscribe::<[f32]>()
            .user_header::<TensorHeader>()
            .enable_safe_overflow(false)
            .create_with_attributes(&AttributeSpecifier::new().define(&key, &value).unwrap())
            .unwrap();
        let err = TensorSubscriber::<f32>::open(&n, &spec("test/versioned", DType::F32, 8, &[]), None)
            .err()
            .unwrap();
        assert!(matches!(err, TransportError::SchemaMismatch { .. }), "{err}");
    }

    #[test]
    fn a_subscriber_that_never_drains_is_skipped_and_named() {
        let base = tempfile::tempdir().unwrap();
        let run = RunDir::create(base.path()).unwrap();
        let s = spec("test/stalled", DType::U8, 8, &[]);
        let laggard = node(&run, "laggard");
        let sub = TensorSubscriber::<u8>::open(&laggard, &s, None).unwrap();
        let n = node(&run, "pub");
        const STALL: Duration = Duration::from_millis(500);
        let mut p = TensorPublisher::<u8>::open(&n, &s, STALL).unwrap();
        assert_eq!(p.subscriber_name(sub.port.id().value()).as_deref(), Some("laggard"));
        p.port.update_connections().unwrap();
        sub.port.update_connections().unwrap();
        let publish = |p: &mut TensorPublisher<u8>, ids: std::ops::Range<u64>| {
            let t = Instant::now();
            for i in ids {
                p.publish(TensorHeader::new(i, DType::U8, &[1]), &[i as u8]).unwrap();
            }
            t.elapsed()
        };
        let received = || -> Vec<u64> {
            std::iter::from_fn(|| sub.receive().unwrap()).map(|r| r.header().clip_id).collect()
        };
        // The buffer holds 4: the first 4 are delivered, the 5th waits the stall timeout and is
        // skipped, and the ten after it are skipped at once (waiting for each would take 5 s).
        let took = publish(&mut p, 0..15);
        assert!(took >= STALL && took < 4 * STALL, "waited once, not once a sample: {took:?}");
        assert_eq!(p.skips(), &BTreeMap::from([("laggard".to_string(), 11)]));
        assert_eq!(received(), [0, 1, 2, 3]);
        // Drained, it has room for the next sample and is waited for again once it is full.
        assert!(publish(&mut p, 15..19) < STALL, "room for four");
        assert!(publish(&mut p, 19..20) >= STALL, "full again: waited for");
        assert_eq!(p.skips()["laggard"], 12);
        // Lagging and full, it is still waited for with the end-of-stream marker.
        assert!(publish(&mut p, 20..21) < STALL, "lagging: skipped at once");
        let t = Instant::now();
        p.publish_end().unwrap();
        assert!(t.elapsed() >= STALL, "the end of the stream is waited for");
        assert_eq!(received(), [15, 16, 17, 18]);
    }
}
