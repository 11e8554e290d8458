//! The services of one pipeline run and the ports on them.
//!
//! Every topic is an iceoryx2 publish-subscribe service `lodestar/RUN/TOPIC`.
//! After each send a publisher rings the topic on the run's wake board
//! ([`crate::wake`]), where the stage processes sleep, and notifies the
//! sibling iceoryx2 event service `lodestar/RUN/TOPIC.event`, whose
//! listeners the launcher's WaitSet sleeps on. Every process opens a topic
//! with the same quality of service ([`Topic::qos`]), so whichever starts
//! first creates it.

use std::fmt::Debug;

use anyhow::{anyhow, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use lodestar_messages::{FrameHeader, Message};

use std::sync::Arc;

use crate::allocations::in_iceoryx2;
use crate::clock::now_ns;
use crate::metrics::Metrics;
use crate::wake::WakeBoard;
use crate::window::TickWindow;

/// The service type: inter-process, shared memory. lodestar's own copy of
/// `ipc::Service` whose loans do not allocate ([`crate::service`]); every
/// process of a run (stages, launcher, tools, benches) names it through this
/// alias, so all of them open the bus with the same service type.
pub type Svc = crate::service::Ipc;

/// Publishers one topic allows: a stage's active instance and its warm spare,
/// a swap's successor of another binary (or, after it, the spare it retires
/// and the new one), a killed instance not yet cleaned up, the launcher and
/// a test's injector.
const MAX_PUBLISHERS: usize = 6;
/// Publishers the stats topic allows: every process of a run publishes there
/// (the five stages and the bridges beside them, each with its warm spare:
/// 14), besides a swap's successor or a retired spare and a killed instance
/// not yet cleaned up.
const MAX_STATS_PUBLISHERS: usize = 24;
/// Subscribers one topic allows.
const MAX_SUBSCRIBERS: usize = 10;
/// Nodes one topic allows (every process of a run with its spares, tools and tests).
const MAX_NODES: usize = 32;

/// A topic of the pipeline.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Topic {
    /// Camera frames (latest-only).
    Frames,
    /// One message a tick from the source: the applied acceleration.
    Ticks,
    /// 2D-3D correspondences of a frame (latest-only).
    Matches,
    /// Pose fixes and their bearings.
    Fixes,
    /// Filter estimates.
    Estimates,
    /// Control commands.
    Commands,
    /// The true state, for the evaluator only.
    Truth,
    /// Periodic per-process statistics.
    Stats,
    /// Requests from the launcher to a stage.
    Requests(String),
    /// Hand-over state for a stage's successor.
    Handover(String),
    /// Requests to the launcher (`lodestar swap`).
    Launcher,
    /// The launcher's answers.
    LauncherReply,
}

impl Topic {
    /// The last part of the service name.
    pub fn path(&self) -> String {
        match self {
            Topic::Frames => "frames".into(),
            Topic::Ticks => "ticks".into(),
            Topic::Matches => "matches".into(),
            Topic::Fixes => "fixes".into(),
            Topic::Estimates => "estimates".into(),
            Topic::Commands => "commands".into(),
            Topic::Truth => "truth".into(),
            Topic::Stats => "stats".into(),
            Topic::Requests(stage) => format!("requests/{stage}"),
            Topic::Handover(stage) => format!("handover/{stage}"),
            Topic::Launcher => "launcher".into(),
            Topic::LauncherReply => "launcher-reply".into(),
        }
    }

    /// The topic's bit on the wake board. The pipeline's own topics and the
    /// request and hand-over topics of its stages and bridges have bits of
    /// their own; other stage names share the upper bits by a hash (a shared
    /// bit only costs a spurious wake-up).
    pub fn wake_bit(&self) -> u64 {
        const PROCESSES: [&str; 7] = [
            "source", "features", "ransac", "pkf", "control", "mavlink", "foxglove",
        ];
        let per_stage = |stage: &str, odd: u32| {
            let index = PROCESSES.iter().position(|p| *p == stage).map_or_else(
                || {
                    let hash = stage.bytes().fold(0x811c_9dc5u32, |h, b| {
                        (h ^ b as u32).wrapping_mul(0x0100_0193)
                    });
                    7 + hash % 20
                },
                |i| i as u32,
            );
            10 + 2 * index + odd
        };
        let bit = match self {
            Topic::Frames => 0,
            Topic::Ticks => 1,
            Topic::Matches => 2,
            Topic::Fixes => 3,
            Topic::Estimates => 4,
            Topic::Commands => 5,
            Topic::Truth => 6,
            Topic::Stats => 7,
            Topic::Launcher => 8,
            Topic::LauncherReply => 9,
            Topic::Requests(stage) => per_stage(stage, 0),
            Topic::Handover(stage) => per_stage(stage, 1),
        };
        1 << bit
    }

    /// Publishers the topic allows.
    pub fn max_publishers(&self) -> usize {
        match self {
            Topic::Stats => MAX_STATS_PUBLISHERS,
            _ => MAX_PUBLISHERS,
        }
    }

    /// `(largest subscriber buffer, history)`. History lets a process that
    /// attaches late (a successor, a restarted stage) get the newest samples.
    pub fn qos(&self) -> (usize, usize) {
        match self {
            Topic::Frames | Topic::Matches => (4, 1),
            Topic::Ticks => (64, 32),
            Topic::Fixes => (64, 8),
            Topic::Estimates | Topic::Commands => (64, 1),
            Topic::Truth | Topic::Stats => (512, 0),
            _ => (16, 0),
        }
    }
}

/// A process's view of one run's services.
pub struct Bus {
    node: Node<Svc>,
    run: String,
    instance: u32,
    wake: Arc<WakeBoard>,
}

impl Bus {
    /// A node named `name` in run `run`; `instance` goes into every stamp it sends.
    pub fn new(run: &str, name: &str, instance: u32) -> Result<Self> {
        set_log_level(LogLevel::Error);
        let node_name: NodeName = format!("{run}-{name}-{instance}")
            .as_str()
            .try_into()
            .map_err(|e| anyhow!("node name for {name}: {e:?}"))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .create::<Svc>()
            .map_err(|e| anyhow!("cannot create the iceoryx2 node of {name}: {e:?}"))?;
        Ok(Self {
            node,
            run: run.to_string(),
            instance,
            wake: WakeBoard::open(run)?,
        })
    }

    /// The run's wake board.
    pub fn wake_board(&self) -> &Arc<WakeBoard> {
        &self.wake
    }

    /// The node.
    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// This process's instance number.
    pub fn instance(&self) -> u32 {
        self.instance
    }

    /// Removes what dead processes left behind (their nodes, ports and shared memory).
    pub fn clean_up_dead_nodes(&self) -> (u64, u64) {
        let state = self.node.try_cleanup_dead_nodes();
        (state.cleanups, state.failed_cleanups)
    }

    /// Names of the dead nodes (crashed processes) of run `run` whose
    /// resources are still in shared memory.
    pub fn dead_nodes_of_run(run: &str) -> Result<Vec<String>> {
        use iceoryx2::node::NodeView;
        let prefix = format!("{run}-");
        let mut dead = Vec::new();
        Node::<Svc>::list(Config::global_config(), |state| {
            if let NodeState::Dead(view) = state {
                if let Some(d) = view.details() {
                    if d.name().as_str().starts_with(&prefix) {
                        dead.push(d.name().to_string());
                    }
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
        Ok(dead)
    }

    fn name(&self, topic: &Topic, suffix: &str) -> Result<ServiceName> {
        let text = format!("lodestar/{}/{}{}", self.run, topic.path(), suffix);
        text.as_str()
            .try_into()
            .map_err(|e| anyhow!("service name {text}: {e:?}"))
    }

    fn event(&self, topic: &Topic) -> Result<PortFactoryEvent> {
        let name = self.name(topic, ".event")?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(topic.max_publishers() + 2)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| anyhow!("cannot open the event service {name}: {e:?}"))
    }

    /// A listener on `topic`'s notifications, for a WaitSet.
    pub fn listener(&self, topic: &Topic) -> Result<Listener<Svc>> {
        self.event(topic)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot listen on {}: {e:?}", topic.path()))
    }

    fn waker(&self, topic: &Topic) -> Result<Waker> {
        let notifier = self
            .event(topic)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot notify on {}: {e:?}", topic.path()))?;
        Ok(Waker {
            wake: Arc::clone(&self.wake),
            bit: topic.wake_bit(),
            notifier,
        })
    }

    fn service<T: Message>(&self, topic: &Topic) -> Result<PortFactoryPubSub<T, ()>> {
        let name = self.name(topic, "")?;
        let (buffer, history) = topic.qos();
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(topic.max_publishers())
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| anyhow!("cannot open the service {name}: {e:?}"))
    }

    /// A publisher on `topic`.
    pub fn output<T: Message>(&self, topic: Topic) -> Result<Output<T>> {
        let service = self.service::<T>(&topic)?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| anyhow!("cannot publish on {}: {e:?}", topic.path()))?;
        Ok(Output {
            waker: self.waker(&topic)?,
            subscribers: SubscriberCount::new(move || {
                service.dynamic_config().number_of_subscribers()
            }),
            publisher,
            instance: self.instance,
            topic,
        })
    }

    /// A subscriber on `topic` keeping up to `buffer` unread samples (1: latest only).
    pub fn input<T: Message>(&self, topic: Topic, buffer: usize) -> Result<Input<T>> {
        let subscriber = self
            .service::<T>(&topic)?
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, topic.qos().0))
            .create()
            .map_err(|e| anyhow!("cannot subscribe to {}: {e:?}", topic.path()))?;
        Ok(Input { subscriber, topic })
    }

    fn frame_service(&self) -> Result<PortFactoryFrames> {
        let name = self.name(&Topic::Frames, "")?;
        let (buffer, history) = Topic::Frames.qos();
        self.node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| anyhow!("cannot open the frame service {name}: {e:?}"))
    }

    /// The frame publisher, for frames of `pixels` bytes.
    pub fn frame_output(&self, pixels: usize) -> Result<FrameOutput> {
        let service = self.frame_service()?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(pixels)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| anyhow!("cannot publish frames: {e:?}"))?;
        Ok(FrameOutput {
            publisher,
            subscribers: SubscriberCount::new(move || {
                service.dynamic_config().number_of_subscribers()
            }),
            waker: self.waker(&Topic::Frames)?,
            instance: self.instance,
        })
    }

    /// A latest-only frame subscriber.
    pub fn frame_input(&self) -> Result<FrameInput> {
        let subscriber = self
            .frame_service()?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| anyhow!("cannot subscribe to frames: {e:?}"))?;
        Ok(FrameInput { subscriber })
    }
}

type PortFactoryEvent = iceoryx2::service::port_factory::event::PortFactory<Svc>;
type PortFactoryPubSub<T, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, H>;
type PortFactoryFrames = PortFactoryPubSub<[u8], FrameHeader>;

/// How many subscribers a service has, to tell when one has attached.
struct SubscriberCount {
    count: Box<dyn Fn() -> usize>,
    seen: std::cell::Cell<usize>,
}

impl SubscriberCount {
    fn new(count: impl Fn() -> usize + 'static) -> Self {
        let seen = count();
        Self {
            count: Box::new(count),
            seen: std::cell::Cell::new(seen),
        }
    }

    /// True when there are more subscribers than at the last call.
    fn grew(&self) -> bool {
        let now = (self.count)();
        let grew = now > self.seen.get();
        self.seen.set(now);
        grew
    }
}

/// How a publisher wakes its topic's subscribers: the stages on the wake
/// board, then the launcher through iceoryx2's event.
struct Waker {
    wake: Arc<WakeBoard>,
    bit: u64,
    notifier: Notifier<Svc>,
}

impl Waker {
    /// Runs `send` between two rings of the board. The ring ahead: a
    /// sleeping listener's core takes tens of microseconds to run it again,
    /// and the send is done well within them, so the wake-up no longer
    /// waits for the send. The ring after it ([`Waker::notify`]) is what
    /// guarantees that no sample goes unnoticed: a listener that looked
    /// before the sample was there and went back to sleep is woken by it
    /// (README, "Wake-ups").
    fn around(&self, send: impl FnOnce() -> Result<()>) -> Result<()> {
        self.wake.ring(self.bit);
        send()?;
        self.notify();
        Ok(())
    }

    fn notify(&self) {
        // A missing listener is not an error: nobody may be subscribed yet.
        self.wake.ring(self.bit);
        let _ = self.notifier.notify();
    }
}

/// A publisher with its notifier.
pub struct Output<T: Message> {
    publisher: Publisher<Svc, T, ()>,
    waker: Waker,
    subscribers: SubscriberCount,
    instance: u32,
    topic: Topic,
}

impl<T: Message> Output<T> {
    /// Stamps `value` with this instance and the publish time, sends it and
    /// wakes the subscribers.
    pub fn send(&self, value: T) -> Result<()> {
        self.publish(value, true)
    }

    /// Sends `value` exactly as given (no stamping): for tests that inject
    /// malformed messages.
    pub fn send_raw(&self, value: T) -> Result<()> {
        self.publish(value, false)
    }

    /// Loans a sample, stamps `value` right before the send when `stamp`,
    /// and sends it between the waker's rings.
    fn publish(&self, mut value: T, stamp: bool) -> Result<()> {
        let sample = in_iceoryx2(|| self.publisher.loan_uninit())
            .map_err(|e| anyhow!("cannot loan a sample on {}: {e:?}", self.topic.path()))?;
        if stamp {
            let stamp = value.stamp_mut();
            stamp.instance = self.instance;
            stamp.publish_ns = now_ns();
        }
        self.waker.around(|| {
            sample
                .write_payload(value)
                .send()
                .map(|_| ())
                .map_err(|e| anyhow!("cannot send on {}: {e:?}", self.topic.path()))
        })
    }

    fn notify(&self) {
        self.waker.notify();
    }

    /// Connects subscribers that attached since the last send and delivers
    /// them the history, waking them only when one has attached (a successor
    /// in standby): the others are not woken for nothing.
    pub fn refresh(&self) {
        let _ = self.publisher.update_connections();
        if self.subscribers.grew() {
            self.notify();
        }
    }
}

/// A subscriber.
pub struct Input<T: Message> {
    subscriber: Subscriber<Svc, T, ()>,
    topic: Topic,
}

impl<T: Message> Input<T> {
    /// The next sample that passes validation; malformed ones are counted as
    /// rejected in `metrics` and skipped. Records the input's age.
    pub fn next_valid(&self, metrics: &mut Metrics) -> Option<Sample<Svc, T, ()>> {
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return None,
                Err(e) => {
                    metrics.note_error(&format!("receive on {}: {e:?}", self.topic.path()));
                    return None;
                }
            };
            match sample.payload().validate() {
                Ok(()) => {
                    metrics.received(sample.payload().stamp().publish_ns);
                    return Some(sample);
                }
                Err(why) => metrics.reject(&self.topic.path(), &why),
            }
        }
    }

    /// Every valid waiting sample, copied out (for small messages).
    pub fn drain(&self, metrics: &mut Metrics) -> Vec<T> {
        let mut out = Vec::new();
        while let Some(s) = self.next_valid(metrics) {
            out.push(*s.payload());
        }
        out
    }

    /// Only the newest valid waiting sample (the stage counts what it skipped
    /// from the gap in ticks).
    pub fn latest(&self, metrics: &mut Metrics) -> Option<Sample<Svc, T, ()>> {
        let mut newest = self.next_valid(metrics)?;
        while let Some(s) = self.next_valid(metrics) {
            newest = s;
        }
        Some(newest)
    }

    /// [`Input::next_valid`] whose tick is also inside `window`; a sample
    /// outside it is rejected and counted under its own reason, one inside
    /// moves the window on.
    pub fn next_within(
        &self,
        window: &mut TickWindow,
        metrics: &mut Metrics,
    ) -> Option<Sample<Svc, T, ()>> {
        loop {
            let sample = self.next_valid(metrics)?;
            let tick = sample.payload().stamp().tick;
            match window.check("stamp.tick", tick) {
                Ok(()) => {
                    window.accept(tick);
                    return Some(sample);
                }
                Err(why) => metrics.reject(&self.topic.path(), &why),
            }
        }
    }

    /// [`Input::drain`] through `window` ([`Input::next_within`]), as an
    /// iterator that copies each sample out as it is taken: nothing is
    /// allocated, so a stage's loop can drain without a heap.
    pub fn drain_within<'a>(
        &'a self,
        window: &'a mut TickWindow,
        metrics: &'a mut Metrics,
    ) -> impl Iterator<Item = T> + 'a {
        std::iter::from_fn(move || self.next_within(window, metrics).map(|s| *s.payload()))
    }

    /// [`Input::latest`] through `window` ([`Input::next_within`]).
    pub fn latest_within(
        &self,
        window: &mut TickWindow,
        metrics: &mut Metrics,
    ) -> Option<Sample<Svc, T, ()>> {
        let mut newest = self.next_within(window, metrics)?;
        while let Some(s) = self.next_within(window, metrics) {
            newest = s;
        }
        Some(newest)
    }

    /// The topic.
    pub fn topic(&self) -> &Topic {
        &self.topic
    }
}

/// The source's frame publisher: frames are rendered straight into loaned
/// shared memory and sent without a copy.
pub struct FrameOutput {
    publisher: Publisher<Svc, [u8], FrameHeader>,
    waker: Waker,
    subscribers: SubscriberCount,
    instance: u32,
}

/// A loaned frame sample being filled in.
pub type FrameSample = SampleMut<Svc, [u8], FrameHeader>;

impl FrameOutput {
    /// Loans a zeroed frame of `pixels` bytes in shared memory.
    pub fn loan(&self, pixels: usize) -> Result<FrameSample> {
        let mut sample = in_iceoryx2(|| self.publisher.loan_slice_uninit(pixels))
            .map_err(|e| anyhow!("cannot loan a frame of {pixels} bytes: {e:?}"))?;
        let payload = sample.payload_mut();
        // SAFETY: a memset of the whole loaned slice (`payload.len()` bytes),
        // after which every byte is initialised.
        unsafe {
            std::ptr::write_bytes(payload.as_mut_ptr(), 0, payload.len());
            Ok(sample.assume_init())
        }
    }

    /// Stamps the header's publish time and this instance, sends and notifies.
    pub fn send(&self, mut sample: FrameSample) -> Result<()> {
        let header = sample.user_header_mut();
        header.stamp.instance = self.instance;
        header.stamp.publish_ns = now_ns();
        self.waker.around(|| {
            sample
                .send()
                .map(|_| ())
                .map_err(|e| anyhow!("cannot send a frame: {e:?}"))
        })
    }

    fn notify(&self) {
        self.waker.notify();
    }

    /// See [`Output::refresh`].
    pub fn refresh(&self) {
        let _ = self.publisher.update_connections();
        if self.subscribers.grew() {
            self.notify();
        }
    }
}

/// A latest-only frame subscriber.
pub struct FrameInput {
    subscriber: Subscriber<Svc, [u8], FrameHeader>,
}

/// A received frame, read in place in shared memory.
pub type FrameRef = Sample<Svc, [u8], FrameHeader>;

impl FrameInput {
    /// The newest valid frame waiting, if any (the stage counts what it
    /// skipped from the gap in ticks).
    pub fn latest(&self, metrics: &mut Metrics) -> Option<FrameRef> {
        self.newest(None, metrics)
    }

    /// [`FrameInput::latest`] whose tick is also inside `window`; a frame
    /// outside it is rejected and counted under its own reason.
    pub fn latest_within(
        &self,
        window: &mut TickWindow,
        metrics: &mut Metrics,
    ) -> Option<FrameRef> {
        self.newest(Some(window), metrics)
    }

    fn newest(
        &self,
        mut window: Option<&mut TickWindow>,
        metrics: &mut Metrics,
    ) -> Option<FrameRef> {
        let mut newest: Option<FrameRef> = None;
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    metrics.note_error(&format!("receive on frames: {e:?}"));
                    break;
                }
            };
            let header = *sample.user_header();
            let valid =
                header
                    .validate_with_len(sample.payload().len())
                    .and_then(|()| match window.as_deref_mut() {
                        Some(w) => w.check("frame.stamp.tick", header.stamp.tick).map(|()| {
                            w.accept(header.stamp.tick);
                        }),
                        None => Ok(()),
                    });
            match valid {
                Ok(()) => {
                    metrics.received(header.stamp.publish_ns);
                    newest = Some(sample);
                }
                Err(why) => metrics.reject("frames", &why),
            }
        }
        newest
    }
}
