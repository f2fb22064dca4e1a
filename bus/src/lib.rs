//! The robohitch bus: iceoryx2 publish/subscribe with event wake-ups.
//!
//! - [`Bus::open`] creates a node under the process set's isolated iceoryx2 config (prefix + root
//!   path from `[bus]`), cleans up resources of dead nodes first, and installs iceoryx2's
//!   SIGTERM/SIGINT handling.
//! - [`Bus::publisher`] / [`Bus::subscriber`] open one topic: a pub/sub service carrying exactly one
//!   [`Message`] type and an event service of the same name. Opening a topic whose existing
//!   service carries another type (e.g. `RgbdFrameV2` against our `RgbdFrameV2`) fails with
//!   [`TopicOpenError::TypeMismatch`] naming both.
//! - Publishers stamp `seq`, `t_publish_ns`, `source`, `schema_version` and `incarnation`; the caller only fills
//!   the payload and `t_capture_ns`. Samples are overwritten oldest-first when a subscriber lags
//!   (`enable_safe_overflow`): a publisher never blocks on a slow reader.
//! - [`Bus::shutdown_requested`] is iceoryx2's termination request, latched.

use core::fmt;
use core::mem::MaybeUninit;
use core::time::Duration;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2_bb_posix::signal::SignalHandler;
use rt_config::clock::monotonic_ns;
use rt_config::BusConfig;
use shared_types::{Message, ProcessId, SCHEMA_VERSION};
use std::sync::atomic::{AtomicBool, Ordering};
use thiserror::Error;

pub use shared_types;

/// Most processes that may share one topic.
const MAX_SUBSCRIBERS: usize = 16;
const MAX_NODES: usize = 32;

#[derive(Debug, Error)]
pub enum BusOpenError {
    #[error("invalid bus setting {what}: {detail}")]
    InvalidSetting { what: &'static str, detail: String },
    #[error("cannot create bus directory {path}: {source}")]
    Directory { path: String, source: std::io::Error },
    #[error("cannot create iceoryx2 node {name}: {detail}")]
    Node { name: String, detail: String },
}

#[derive(Debug, Error)]
pub enum TopicOpenError {
    #[error("invalid topic name {topic:?}: {detail}")]
    InvalidName { topic: String, detail: String },
    #[error("topic {topic} carries {found}, but this process expects {expected}")]
    TypeMismatch { topic: String, expected: &'static str, found: String },
    #[error("cannot open topic {topic}: {detail}")]
    Service { topic: String, detail: String },
    #[error("cannot create {port} on topic {topic}: {detail}")]
    Port { topic: String, port: &'static str, detail: String },
}

#[derive(Debug, Error)]
pub enum PublishError {
    #[error("cannot loan a sample on {topic}: {detail}")]
    Loan { topic: &'static str, detail: &'static str },
    #[error("cannot send on {topic}: {detail}")]
    Send { topic: &'static str, detail: &'static str },
}

#[derive(Debug, Error)]
pub enum ReceiveError {
    #[error("cannot receive on {topic}: {detail}")]
    Receive { topic: &'static str, detail: &'static str },
}

#[derive(Debug, Error)]
pub enum WaitError {
    #[error("cannot wait on {topic}: {detail}")]
    Wait { topic: &'static str, detail: &'static str },
}

static SHUTDOWN: AtomicBool = AtomicBool::new(false);

/// True once SIGTERM or SIGINT arrived (iceoryx2's termination request), latched: iceoryx2's
/// signal handler reports a signal once, and several loops may ask.
pub fn shutdown_requested() -> bool {
    if SHUTDOWN.load(Ordering::Relaxed) {
        return true;
    }
    if SignalHandler::termination_requested() {
        SHUTDOWN.store(true, Ordering::Relaxed);
        return true;
    }
    false
}

/// Ask this process's loops to stop (as a signal would), e.g. after a `--duration-s` elapsed.
pub fn request_shutdown() {
    SHUTDOWN.store(true, Ordering::Relaxed);
}

/// The iceoryx2 config of a process set: same prefix and root path in every process of it.
pub fn iceoryx_config(cfg: &BusConfig) -> Result<iceoryx2::config::Config, BusOpenError> {
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(cfg.prefix.as_bytes())
        .map_err(|e| BusOpenError::InvalidSetting { what: "bus.prefix", detail: format!("{e:?}") })?;
    let root = cfg.root_path.to_str().ok_or_else(|| BusOpenError::InvalidSetting {
        what: "bus.root_path",
        detail: "not UTF-8".into(),
    })?;
    // iceoryx2 appends names to the root path directly: keep the trailing separator.
    let root = if root.ends_with('/') { root.to_string() } else { format!("{root}/") };
    let path = Path::new(root.as_bytes())
        .map_err(|e| BusOpenError::InvalidSetting { what: "bus.root_path", detail: format!("{e:?}") })?;
    config.global.set_root_path(&path);
    Ok(config)
}

/// Alive and dead nodes of a process set's iceoryx2 domain.
pub fn domain_nodes(cfg: &BusConfig) -> Result<(usize, usize), BusOpenError> {
    let config = iceoryx_config(cfg)?;
    let (mut alive, mut dead) = (0, 0);
    let listed = Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(_) => dead += 1,
            _ => {}
        }
        CallbackProgression::Continue
    });
    // A domain that was never used has no node directory yet: that is zero nodes.
    if listed.is_err() && !cfg.root_path.join("nodes").exists() {
        return Ok((0, 0));
    }
    listed.map_err(|e| BusOpenError::Node { name: "list".into(), detail: format!("{e:?}") })?;
    Ok((alive, dead))
}

/// Removes what a finished process set leaves in shared memory: dead nodes' resources and the
/// domain's persistent management segment (a node counter iceoryx2 keeps per prefix). Does
/// nothing and returns false while any node of the domain is alive.
pub fn remove_idle_domain(cfg: &BusConfig) -> Result<bool, BusOpenError> {
    let config = iceoryx_config(cfg)?;
    let mut alive = 0;
    let _ = Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            _ => {}
        }
        CallbackProgression::Continue
    });
    if alive > 0 {
        return Ok(false);
    }
    // SAFETY: no node of this domain is alive, so no process uses the segment.
    let removed = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) };
    removed.map_err(|e| BusOpenError::Node { name: "domain".into(), detail: format!("{e:?}") })
}

/// Files a process set's domain has in shared memory and its root directory (for leak checks).
pub fn domain_files(cfg: &BusConfig) -> Vec<String> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with(&cfg.prefix) {
                out.push(format!("/dev/shm/{name}"));
            }
        }
    }
    for sub in ["nodes", "services"] {
        if let Ok(entries) = std::fs::read_dir(cfg.root_path.join(sub)) {
            for e in entries.flatten() {
                out.push(e.path().display().to_string());
            }
        }
    }
    out.sort();
    out
}

/// One process's connection to the bus.
pub struct Bus {
    node: Node<ipc::Service>,
    config: iceoryx2::config::Config,
    source: ProcessId,
    dead_nodes_cleaned: u64,
}

impl fmt::Debug for Bus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Bus").field("node", &self.node.name()).field("source", &self.source).finish()
    }
}

static INCARNATION: std::sync::OnceLock<u64> = std::sync::OnceLock::new();

/// This process's incarnation, stamped into every header it publishes: CLOCK_MONOTONIC ns when
/// it first opened a bus (a restarted process gets a new one; never 0).
pub fn incarnation() -> u64 {
    *INCARNATION.get_or_init(|| monotonic_ns().max(1))
}

impl Bus {
    /// Opens the bus as `node_name`, publishing with `source` in every header.
    pub fn open(cfg: &BusConfig, node_name: &str, source: ProcessId) -> Result<Bus, BusOpenError> {
        let config = iceoryx_config(cfg)?;
        incarnation();
        std::fs::create_dir_all(&cfg.root_path).map_err(|source| BusOpenError::Directory {
            path: cfg.root_path.display().to_string(),
            source,
        })?;
        let name = NodeName::new(node_name)
            .map_err(|e| BusOpenError::InvalidSetting { what: "node name", detail: format!("{e:?}") })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| BusOpenError::Node { name: node_name.to_string(), detail: format!("{e:?}") })?;
        // Resources of processes that were killed (kill -9, OOM, crash) would otherwise linger
        // until someone opens their services; clean them before this process starts using them.
        let cleaned = node.try_cleanup_dead_nodes();
        // Installs iceoryx2's SIGTERM/SIGINT handler now rather than lazily on the first wait.
        let _ = SignalHandler::termination_requested();
        Ok(Bus { node, config, source, dead_nodes_cleaned: cleaned.cleanups })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    pub fn iceoryx_config(&self) -> &iceoryx2::config::Config {
        &self.config
    }

    /// Dead nodes whose resources were removed when this bus was opened.
    pub fn dead_nodes_cleaned(&self) -> u64 {
        self.dead_nodes_cleaned
    }

    /// Removes resources of nodes that died since; call periodically in supervisors.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    pub fn shutdown_requested(&self) -> bool {
        shutdown_requested()
    }

    fn service_name(topic: &str) -> Result<ServiceName, TopicOpenError> {
        ServiceName::new(topic)
            .map_err(|e| TopicOpenError::InvalidName { topic: topic.to_string(), detail: format!("{e:?}") })
    }

    /// Refuses early, with both names, when the topic exists with another payload type.
    fn check_existing_type(&self, name: &ServiceName, topic: &str, expected: &'static str) -> Result<(), TopicOpenError> {
        let details = <ipc::Service as iceoryx2::service::Service>::details(
            name,
            &self.config,
            iceoryx2::service::messaging_pattern::MessagingPattern::PublishSubscribe,
        );
        if let Ok(Some(d)) = details {
            let found = d.static_details.publish_subscribe().message_type_details().payload.type_name().to_string();
            if found != expected {
                return Err(TopicOpenError::TypeMismatch { topic: topic.to_string(), expected, found });
            }
        }
        Ok(())
    }

    /// The event service that wakes a topic's subscribers.
    fn open_event(
        &self,
        name: &ServiceName,
        topic: &str,
        max_notifiers: usize,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, TopicOpenError> {
        self.node
            .service_builder(name)
            .event()
            .max_notifiers(max_notifiers.max(2))
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| TopicOpenError::Service { topic: format!("{topic} (event)"), detail: format!("{e:?}") })
    }

    fn open_service<T: Message>(
        &self,
        topic: &str,
    ) -> Result<(PortFactoryPubSub<T>, iceoryx2::service::port_factory::event::PortFactory<ipc::Service>), TopicOpenError>
    {
        let name = Self::service_name(topic)?;
        self.check_existing_type(&name, topic, T::TYPE_NAME)?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(true)
            .history_size(0)
            .subscriber_max_buffer_size(T::SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(T::MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| {
                // A racing creator with another type shows up here rather than in the pre-check.
                if let Err(mismatch) = self.check_existing_type(&name, topic, T::TYPE_NAME) {
                    return mismatch;
                }
                TopicOpenError::Service { topic: topic.to_string(), detail: format!("{e:?}") }
            })?;
        let event = self.open_event(&name, topic, T::MAX_PUBLISHERS)?;
        Ok((pubsub, event))
    }

    /// Publisher of `T` on `topic`.
    pub fn publisher<T: Message>(&self, topic: &'static str) -> Result<Publisher<T>, TopicOpenError> {
        let (pubsub, event) = self.open_service::<T>(topic)?;
        let port = |port: &'static str, e: String| TopicOpenError::Port { topic: topic.to_string(), port, detail: e };
        let publisher = pubsub
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| port("publisher", format!("{e:?}")))?;
        let notifier = event.notifier_builder().create().map_err(|e| port("notifier", format!("{e:?}")))?;
        Ok(Publisher { topic, publisher, notifier, seq: 0, source: self.source as u32 })
    }

    /// Subscriber of `T` on `topic`, with a listener to sleep on until a publisher sends.
    pub fn subscriber<T: Message>(&self, topic: &'static str) -> Result<Subscriber<T>, TopicOpenError> {
        let (pubsub, event) = self.open_service::<T>(topic)?;
        let port = |port: &'static str, e: String| TopicOpenError::Port { topic: topic.to_string(), port, detail: e };
        let subscriber = pubsub.subscriber_builder().create().map_err(|e| port("subscriber", format!("{e:?}")))?;
        let listener = event.listener_builder().create().map_err(|e| port("listener", format!("{e:?}")))?;
        Ok(Subscriber { topic, subscriber, listener })
    }
}

type PortFactoryPubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;

/// Publishing side of one topic.
pub struct Publisher<T: Message> {
    topic: &'static str,
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    seq: u64,
    source: u32,
}

impl<T: Message> fmt::Debug for Publisher<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Publisher").field("topic", &self.topic).field("seq", &self.seq).finish()
    }
}

impl<T: Message> Publisher<T> {
    pub fn topic(&self) -> &'static str {
        self.topic
    }

    /// Seq of the last message sent (0 = none yet).
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// Continue numbering after `seq` (a restarted process that persisted its last seq).
    pub fn resume_after(&mut self, seq: u64) {
        self.seq = self.seq.max(seq);
    }

    /// Loans a zero-initialised sample in shared memory, lets `fill` write it in place, stamps
    /// the header and sends it. Returns the seq. No heap allocation.
    pub fn publish(&mut self, fill: impl FnOnce(&mut T)) -> Result<u64, PublishError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|_| PublishError::Loan { topic: self.topic, detail: "no free sample (too many loans)" })?;
        // SAFETY: `Message` guarantees the all-zero bit pattern is a valid T.
        let sample = unsafe {
            core::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
            sample.assume_init()
        };
        self.finish(sample, fill)
    }

    /// Like [`publish`](Self::publish) but without zeroing: `fill` must initialise *every* field
    /// of the payload (used for 1.5 MB frames that are overwritten completely anyway).
    ///
    /// # Safety
    /// After `fill` returns, every field of the `MaybeUninit<T>` must be initialised.
    pub unsafe fn publish_uninit(&mut self, fill: impl FnOnce(&mut MaybeUninit<T>)) -> Result<u64, PublishError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|_| PublishError::Loan { topic: self.topic, detail: "no free sample (too many loans)" })?;
        fill(sample.payload_mut());
        // SAFETY: guaranteed by the caller.
        let sample = unsafe { sample.assume_init() };
        self.finish(sample, |_| {})
    }

    fn finish(
        &mut self,
        mut sample: iceoryx2::sample_mut::SampleMut<ipc::Service, T, ()>,
        fill: impl FnOnce(&mut T),
    ) -> Result<u64, PublishError> {
        fill(sample.payload_mut());
        let seq = self.seq + 1;
        let h = sample.payload_mut().header_mut();
        h.seq = seq;
        h.source = self.source;
        h.schema_version = SCHEMA_VERSION;
        h.incarnation = incarnation();
        h.t_publish_ns = monotonic_ns();
        sample.send().map_err(|_| PublishError::Send { topic: self.topic, detail: "send failed" })?;
        self.seq = seq;
        // A failed wake-up only delays a reader until its next timeout; the sample is out.
        let _ = self.notifier.notify();
        Ok(seq)
    }
}

/// Subscribing side of one topic.
pub struct Subscriber<T: Message> {
    topic: &'static str,
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
}

impl<T: Message> fmt::Debug for Subscriber<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Subscriber").field("topic", &self.topic).finish()
    }
}

/// A received message, borrowed from shared memory until dropped.
pub type Received<T> = Sample<ipc::Service, T, ()>;

impl<T: Message> Subscriber<T> {
    pub fn topic(&self) -> &'static str {
        self.topic
    }

    /// Next buffered message, oldest first, without waiting.
    pub fn receive(&self) -> Result<Option<Received<T>>, ReceiveError> {
        self.subscriber
            .receive()
            .map_err(|_| ReceiveError::Receive { topic: self.topic, detail: "receive failed" })
    }

    /// The newest buffered message, dropping older ones (for consumers that only want fresh data).
    pub fn receive_latest(&self) -> Result<Option<Received<T>>, ReceiveError> {
        let mut latest = None;
        while let Some(s) = self.receive()? {
            latest = Some(s);
        }
        Ok(latest)
    }

    /// Sleeps until a publisher notifies or `timeout` passes; returns whether it was woken.
    /// A signal (SIGTERM) also ends the wait early: check [`shutdown_requested`] after it.
    pub fn wait(&self, timeout: Duration) -> Result<bool, WaitError> {
        if self.subscriber.has_samples().unwrap_or(false) {
            // Drain pending notifications so the next wait really sleeps.
            let _ = self.listener.try_wait(|_| {});
            return Ok(true);
        }
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
            Err(_) => Err(WaitError::Wait { topic: self.topic, detail: "listener wait failed" }),
        }
    }
}

#[cfg(test)]
mod tests;

/// Publishing side of a slice topic: `[T]` payload (e.g. a point cloud) with a user header `H`
/// that carries the common message header. The payload grows (power of two) when a longer slice
/// is sent than the publisher was created for.
pub struct SlicePublisher<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default> {
    topic: &'static str,
    publisher: IoxPublisher<ipc::Service, [T], H>,
    notifier: Notifier<ipc::Service>,
    seq: u64,
    source: u32,
}

/// Subscribing side of a slice topic.
pub struct SliceSubscriber<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default> {
    topic: &'static str,
    subscriber: IoxSubscriber<ipc::Service, [T], H>,
    listener: Listener<ipc::Service>,
}

/// The publish–subscribe and event services of one slice topic.
type SlicePorts<T, H> = (
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], H>,
    iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
);

impl Bus {
    fn open_slice_service<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default>(
        &self,
        topic: &str,
    ) -> Result<SlicePorts<T, H>, TopicOpenError> {
        let name = Self::service_name(topic)?;
        // SAFETY: reads the type name the derive generated (no other effect).
        self.check_existing_type(&name, topic, unsafe { <T as ZeroCopySend>::type_name() })?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .enable_safe_overflow(true)
            .history_size(0)
            .subscriber_max_buffer_size(H::SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(H::MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| TopicOpenError::Service { topic: topic.to_string(), detail: format!("{e:?}") })?;
        let event = self.open_event(&name, topic, H::MAX_PUBLISHERS)?;
        Ok((pubsub, event))
    }

    /// Publisher of `[T]` slices with header `H` on `topic`, sized for `initial_len` elements.
    pub fn slice_publisher<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default>(
        &self,
        topic: &'static str,
        initial_len: usize,
    ) -> Result<SlicePublisher<T, H>, TopicOpenError> {
        let (pubsub, event) = self.open_slice_service::<T, H>(topic)?;
        let port = |port: &'static str, e: String| TopicOpenError::Port { topic: topic.to_string(), port, detail: e };
        let publisher = pubsub
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| port("publisher", format!("{e:?}")))?;
        let notifier = event.notifier_builder().create().map_err(|e| port("notifier", format!("{e:?}")))?;
        Ok(SlicePublisher { topic, publisher, notifier, seq: 0, source: self.source as u32 })
    }

    pub fn slice_subscriber<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default>(
        &self,
        topic: &'static str,
    ) -> Result<SliceSubscriber<T, H>, TopicOpenError> {
        let (pubsub, event) = self.open_slice_service::<T, H>(topic)?;
        let port = |port: &'static str, e: String| TopicOpenError::Port { topic: topic.to_string(), port, detail: e };
        let subscriber = pubsub.subscriber_builder().create().map_err(|e| port("subscriber", format!("{e:?}")))?;
        let listener = event.listener_builder().create().map_err(|e| port("listener", format!("{e:?}")))?;
        Ok(SliceSubscriber { topic, subscriber, listener })
    }
}

impl<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default> SlicePublisher<T, H> {
    /// Copies `data` into a loaned slice, lets `fill` write the user header, stamps it, sends.
    /// Allocation-free unless `data` is longer than any slice sent before (then the shared
    /// segment grows once).
    pub fn publish(&mut self, data: &[T], fill: impl FnOnce(&mut H)) -> Result<u64, PublishError> {
        let sample = self
            .publisher
            .loan_slice_uninit(data.len())
            .map_err(|_| PublishError::Loan { topic: self.topic, detail: "cannot loan a slice of that length" })?;
        let mut sample = sample.write_from_slice(data);
        let seq = self.seq + 1;
        {
            let h = sample.user_header_mut();
            fill(h);
            let mh = h.header_mut();
            mh.seq = seq;
            mh.source = self.source;
            mh.schema_version = SCHEMA_VERSION;
            mh.incarnation = incarnation();
            mh.t_publish_ns = monotonic_ns();
        }
        sample.send().map_err(|_| PublishError::Send { topic: self.topic, detail: "send failed" })?;
        self.seq = seq;
        let _ = self.notifier.notify();
        Ok(seq)
    }
}

/// A received slice message, borrowed from shared memory until dropped.
pub type ReceivedSlice<T, H> = Sample<ipc::Service, [T], H>;

impl<T: ZeroCopySend + Copy + fmt::Debug + 'static, H: Message + Default> SliceSubscriber<T, H> {
    pub fn receive(&self) -> Result<Option<ReceivedSlice<T, H>>, ReceiveError> {
        self.subscriber
            .receive()
            .map_err(|_| ReceiveError::Receive { topic: self.topic, detail: "receive failed" })
    }

    pub fn wait(&self, timeout: Duration) -> Result<bool, WaitError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
            Err(_) => Err(WaitError::Wait { topic: self.topic, detail: "listener wait failed" }),
        }
    }
}

/// Isolated bus settings for tests: a unique prefix and a fresh root directory, so tests (and
/// test binaries) run in parallel without seeing each other's services.
pub mod testing {
    use rt_config::BusConfig;
    use std::sync::atomic::{AtomicU32, Ordering};

    static COUNTER: AtomicU32 = AtomicU32::new(0);

    pub fn isolated_bus_config(tag: &str) -> BusConfig {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let nanos = rt_config::clock::monotonic_ns() % 1_000_000;
        let tag: String = tag.chars().take(4).collect();
        // Short on purpose: iceoryx2 puts root path + prefix into Unix socket paths (≤ 108 bytes).
        let prefix = format!("t{tag}{n}_{}_{}_", pid % 100_000, nanos % 1000);
        let root = std::path::PathBuf::from("/tmp/rht").join(&prefix);
        BusConfig { prefix, root_path: root }
    }

    /// An isolated domain that removes its shared memory and directories when dropped (drop it
    /// after every node of the test).
    #[derive(Debug)]
    pub struct TestDomain {
        pub cfg: BusConfig,
    }

    impl TestDomain {
        pub fn new(tag: &str) -> TestDomain {
            TestDomain { cfg: isolated_bus_config(tag) }
        }
    }

    impl Drop for TestDomain {
        fn drop(&mut self) {
            let _ = crate::remove_idle_domain(&self.cfg);
            let _ = std::fs::remove_dir_all(&self.cfg.root_path);
        }
    }
}
