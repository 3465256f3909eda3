//! The onboard bus: iceoryx2 publish-subscribe in shared memory, with an event service per
//! topic so that consumers sleep in a WaitSet until data arrives instead of polling.
//!
//! Every topic of a car lives under `fastrlap/<car>/<topic>`; its settings (history, buffer
//! depth, number of ports) are fixed here so that all processes open it identically.
// Unsafe: messages are written in place in shared memory (loan_uninit, placement_default).
#![allow(unsafe_code)]

use std::cell::RefCell;
use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::NodeWaitFailure;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::{WaitSetGuard, WaitSetRunResult};

use crate::clock::monotonic_ns;
use crate::messages::{
    CameraFrame, Command, EstopRequest, Features, Heartbeat, ModelUpdate, SimTruth, Stamp,
    StepRecord, TelemetryEvent, TelemetryKind, TrainerProgress, VehicleState,
};

/// The iceoryx2 service flavour used everywhere: inter-process, single-threaded ports.
pub type Ipc = ipc::Service;

pub use iceoryx2::prelude::WaitSet;

/// Why a wait ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Something attached has data or events.
    Data,
    /// The timeout passed (or an interval attachment fired).
    Timeout,
    /// SIGINT or SIGTERM: the process should stop.
    Terminate,
}

/// Sleeps in `waitset` until an attachment fires, `timeout` passes, or termination is
/// requested. Attachments are not told apart: consumers drain all their subscribers.
pub fn wait(waitset: &WaitSet<Ipc>, timeout: Duration) -> Result<Wake, BusError> {
    let mut woke = false;
    let result = waitset
        .wait_and_process_once_with_timeout(
            |_| {
                woke = true;
                CallbackProgression::Continue
            },
            timeout,
        )
        .map_err(|e| fail("wait for events", e))?;
    Ok(match result {
        WaitSetRunResult::TerminationRequest => Wake::Terminate,
        // Any signal cuts the wait short (EINTR), a SIGCONT after a SIGSTOP among them; a
        // SIGINT or SIGTERM is reported as a termination request by the next check.
        WaitSetRunResult::Interrupt => Wake::Timeout,
        _ if woke => Wake::Data,
        _ => Wake::Timeout,
    })
}

/// Makes each of `listeners` wake `waitset` for as long as the returned guards live.
pub fn attach<'w, 'l>(
    waitset: &'w WaitSet<Ipc>,
    listeners: impl IntoIterator<Item = &'l Listener<Ipc>>,
) -> Result<Vec<WaitSetGuard<'w, 'l, Ipc>>, BusError> {
    listeners
        .into_iter()
        .map(|l| {
            waitset
                .attach_notification(l)
                .map_err(|e| fail("attach a topic to a WaitSet", e))
        })
        .collect()
}

/// What a publisher does when a subscriber's queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// That subscriber misses the new sample (it sees a gap in the sequence numbers); the
    /// publisher never waits. For a car in real time: a slow consumer must not stall it.
    Lossy,
    /// The publisher waits until there is room: a slow consumer slows the publisher and
    /// nothing is lost. For lockstep simulation.
    Lossless,
}

/// Who published a sample and where it falls in that publisher's stream. The bus writes it
/// into every sample's user header, so that each subscriber takes a sample once and never
/// one older than the newest it has taken, whatever iceoryx2 hands it (see [`Taken`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("fastrlap::Origin/1")]
pub struct Origin {
    /// The publisher instance: CLOCK_MONOTONIC when it was created, ns, so a restarted
    /// publisher has a larger one than the process it replaces.
    pub instance: u64,
    /// Position in that instance's stream, from 0.
    pub seq: u64,
}

/// Why the bus could not be used.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("invalid car name {0:?}: use lower-case letters, digits, '-' and '_'")]
    InvalidCarName(String),
    #[error("bus: cannot {what}: {detail}")]
    Iceoryx { what: String, detail: String },
}

fn fail(what: impl Into<String>, e: impl Debug) -> BusError {
    BusError::Iceoryx {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

/// A message type with its place on the bus.
///
/// # Safety
/// `Self` must be plain data for which `PlacementDefault` writes a valid value.
pub unsafe trait Topic: ZeroCopySend + PlacementDefault + Debug + 'static {
    /// Last part of the service name, e.g. `camera`.
    const NAME: &'static str;
    /// Samples a new subscriber receives from before it connected. Fewer than `BUFFER`:
    /// iceoryx2 hands the history over when the publisher next sends, then delivers that
    /// sample to the same queue, so a history that fills the queue drops it.
    const HISTORY: usize;
    /// Deepest per-subscriber queue (a recorder asks for this much).
    const MAX_BUFFER: usize;
    /// Queue depth of a subscriber that acts on the latest data.
    const BUFFER: usize;
    /// Subscribers at most (recorders, tools and restarts included).
    const MAX_SUBSCRIBERS: usize = 8;
    /// Publishers at most (a restarted process overlaps its dead predecessor).
    const MAX_PUBLISHERS: usize = 2;
    /// Whether one process at a time publishes it (the sensors' frames, say), so that a
    /// newer publisher instance replaces the older: what an older one still delivers is
    /// refused. Commands and telemetry have several live publishers.
    const ONE_SOURCE: bool = true;
}

macro_rules! topic {
    ($t:ty, $name:literal, history $h:literal, buffer $b:literal, max_buffer $m:literal
     $(, publishers $p:literal)?) => {
        // SAFETY: every message type is plain data whose placement default is all zeros.
        unsafe impl Topic for $t {
            const NAME: &'static str = $name;
            const HISTORY: usize = $h;
            const MAX_BUFFER: usize = $m;
            const BUFFER: usize = $b;
            $(const MAX_PUBLISHERS: usize = $p; const ONE_SOURCE: bool = false;)?
        }
        const _: () = assert!($h < $b, "a topic's history must leave room in the queue");
    };
}

topic!(CameraFrame, "camera", history 1, buffer 4, max_buffer 64);
topic!(VehicleState, "state", history 1, buffer 16, max_buffer 256);
topic!(Command, "command", history 1, buffer 16, max_buffer 256, publishers 4);
topic!(Features, "features", history 1, buffer 8, max_buffer 64);
// History: a restarted uplink gets the last 19 s of steps again (it drops those it spooled);
// the queue's other 64 places hold what is published before it drains the history.
topic!(StepRecord, "steps", history 192, buffer 256, max_buffer 256);
topic!(TelemetryEvent, "telemetry", history 16, buffer 256, max_buffer 256, publishers 8);
topic!(SimTruth, "truth", history 1, buffer 16, max_buffer 256);
topic!(ModelUpdate, "model", history 1, buffer 4, max_buffer 4);
topic!(TrainerProgress, "trainer", history 1, buffer 4, max_buffer 16);
// Each service's last beat reaches a `fastrlap status` that joins later (history per publisher).
// No history: a latch is the sensors' to hold (and to report in every state), never a
// request replayed to a restarted subscriber.
topic!(EstopRequest, "estop", history 0, buffer 16, max_buffer 64, publishers 8);
topic!(Heartbeat, "health", history 1, buffer 64, max_buffer 64, publishers 12);

/// Checks a car name for use in service names and zenoh keys.
pub fn validate_car_name(car: &str) -> Result<(), BusError> {
    let ok = !car.is_empty()
        && car.len() <= 64
        && car
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(BusError::InvalidCarName(car.to_string()))
    }
}

/// `fastrlap/<car>/<topic>`.
pub fn service_name(car: &str, topic: &str) -> String {
    format!("fastrlap/{car}/{topic}")
}

/// One process's connection to a car's bus.
pub struct Bus {
    node: Node<Ipc>,
    car: String,
}

impl Bus {
    /// Joins the bus of `car` as node `node_name` (shown by iceoryx2's tools). Stale
    /// resources of processes that died are cleaned up here.
    pub fn open(car: &str, node_name: &str) -> Result<Bus, BusError> {
        validate_car_name(car)?;
        let name = NodeName::new(node_name).map_err(|e| fail("name the node", e))?;
        // An explicit (default) config: iceoryx2 then does not look for a config file.
        let node = NodeBuilder::new()
            .config(&Config::default())
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| fail("create an iceoryx2 node", e))?;
        Ok(Bus {
            node,
            car: car.to_string(),
        })
    }

    pub fn car(&self) -> &str {
        &self.car
    }

    fn names<T: Topic>(&self) -> Result<(ServiceName, String), BusError> {
        let text = service_name(&self.car, T::NAME);
        let name = ServiceName::new(&text).map_err(|e| fail(format!("name {text}"), e))?;
        Ok((name, text))
    }

    fn pubsub<T: Topic>(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, Origin>,
        BusError,
    > {
        let (name, text) = self.names::<T>()?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .user_header::<Origin>()
            .history_size(T::HISTORY)
            .subscriber_max_buffer_size(T::MAX_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .max_subscribers(T::MAX_SUBSCRIBERS)
            .max_publishers(T::MAX_PUBLISHERS)
            // A full queue is the publisher's decision (see `Delivery`), never a silent
            // overwrite.
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(format!("open {text}"), e))
    }

    fn event<T: Topic>(
        &self,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        let (name, text) = self.names::<T>()?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(T::MAX_PUBLISHERS + 2)
            .max_listeners(T::MAX_SUBSCRIBERS)
            .open_or_create()
            .map_err(|e| fail(format!("open the event service of {text}"), e))
    }

    /// A publisher of `T` on this car's bus that never blocks (see [`Delivery::Lossy`]).
    pub fn publisher<T: Topic>(&self) -> Result<BusPublisher<T>, BusError> {
        self.publisher_with(Delivery::Lossy)
    }

    /// A publisher of `T` on this car's bus.
    pub fn publisher_with<T: Topic>(
        &self,
        delivery: Delivery,
    ) -> Result<BusPublisher<T>, BusError> {
        let service = self.pubsub::<T>()?;
        let builder = service.publisher_builder();
        let builder = match delivery {
            Delivery::Lossy => builder.backpressure_strategy(BackpressureStrategy::DiscardData),
            Delivery::Lossless => builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(|_: &BackpressureInfo| {
                    // Give up only when the process is asked to stop.
                    if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
                        BackpressureAction::DiscardData
                    } else {
                        BackpressureAction::Retry
                    }
                }),
        };
        let publisher = builder
            .create()
            .map_err(|e| fail(format!("publish {}", service_name(&self.car, T::NAME)), e))?;
        let notifier = self
            .event::<T>()?
            .notifier_builder()
            .create()
            .map_err(|e| fail("create a notifier", e))?;
        Ok(BusPublisher {
            publisher,
            notifier,
            instance: monotonic_ns(),
            seq: 0,
        })
    }

    /// A subscriber of `T` that keeps the `T::BUFFER` newest samples.
    pub fn subscriber<T: Topic>(&self) -> Result<BusSubscriber<T>, BusError> {
        self.subscriber_with_buffer(T::BUFFER)
    }

    /// A subscriber of `T` that keeps up to `buffer` samples (at most `T::MAX_BUFFER`):
    /// a recorder asks for the most so that a slow disk does not drop data.
    pub fn subscriber_with_buffer<T: Topic>(
        &self,
        buffer: usize,
    ) -> Result<BusSubscriber<T>, BusError> {
        let subscriber = self
            .pubsub::<T>()?
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, T::MAX_BUFFER))
            .create()
            .map_err(|e| fail(format!("subscribe {}", service_name(&self.car, T::NAME)), e))?;
        let listener = self
            .event::<T>()?
            .listener_builder()
            .create()
            .map_err(|e| fail("create a listener", e))?;
        Ok(BusSubscriber {
            subscriber,
            listener,
            taken: RefCell::new(Taken::default()),
        })
    }

    /// Subscribers currently connected to topic `T` (to wait until a consumer is ready).
    pub fn subscriber_count<T: Topic>(&self) -> Result<usize, BusError> {
        Ok(self.pubsub::<T>()?.dynamic_config().number_of_subscribers())
    }

    /// A WaitSet that also wakes on SIGINT/SIGTERM.
    pub fn waitset(&self) -> Result<WaitSet<Ipc>, BusError> {
        WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| fail("create a WaitSet", e))
    }

    /// Whether SIGINT or SIGTERM asked this process to stop.
    pub fn termination_requested(&self) -> bool {
        loop {
            match self.node.wait(Duration::ZERO) {
                // A signal cut the zero-length sleep short; it need not be SIGINT or SIGTERM.
                Err(NodeWaitFailure::Interrupt) => continue,
                Err(NodeWaitFailure::TerminationRequest) => return true,
                _ => return false,
            }
        }
    }

    /// Sleeps up to `timeout` (less where a signal cuts it short); false if termination was
    /// requested.
    pub fn sleep(&self, timeout: Duration) -> bool {
        match self.node.wait(timeout) {
            Ok(()) => true,
            Err(NodeWaitFailure::Interrupt) => !self.termination_requested(),
            Err(_) => false,
        }
    }
}

/// Publishes `T`, writing each message in place in shared memory, and wakes subscribers.
pub struct BusPublisher<T: Topic> {
    publisher: Publisher<Ipc, T, Origin>,
    notifier: Notifier<Ipc>,
    instance: u64,
    seq: u64,
}

impl<T: Topic> BusPublisher<T> {
    /// The stamp the next message gets if captured now.
    pub fn next_stamp(&self) -> Stamp {
        Stamp {
            seq: self.seq,
            capture_ns: monotonic_ns(),
            instance: self.instance,
        }
    }

    /// Loans a sample, initialises it in place, lets `fill` write it (the stamp of this
    /// message, captured now, is passed in), sends it and notifies listeners. Returns the
    /// sequence number used.
    pub fn publish(&mut self, fill: impl FnOnce(&mut T, Stamp)) -> Result<u64, BusError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| fail("loan a sample", e))?;
        let stamp = self.next_stamp();
        *sample.user_header_mut() = Origin {
            instance: self.instance,
            seq: stamp.seq,
        };
        // SAFETY: the pointer is the sample's own aligned, unused payload memory.
        unsafe { T::placement_default(sample.payload_mut().as_mut_ptr()) };
        // SAFETY: placement_default initialised the payload.
        let mut sample = unsafe { sample.assume_init() };
        fill(sample.payload_mut(), stamp);
        sample.send().map_err(|e| fail("send a sample", e))?;
        self.seq += 1;
        self.notifier
            .notify()
            .map_err(|e| fail("notify subscribers", e))?;
        Ok(stamp.seq)
    }

    /// Connects subscribers that joined since the last send, hands them the history and
    /// wakes them. Publishers that wait in lockstep call it while idle: a consumer restarted
    /// meanwhile gets the sample the car is waiting on instead of waiting for the next one.
    pub fn offer_history(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(|e| fail("update connections", e))?;
        self.notifier
            .notify()
            .map_err(|e| fail("notify subscribers", e))?;
        Ok(())
    }
}

impl BusPublisher<TelemetryEvent> {
    /// Publishes one event, captured now, that happened at `sensor_time_ns`.
    pub fn event(
        &mut self,
        sensor_time_ns: u64,
        kind: TelemetryKind,
        index: i64,
        value: f64,
        text: &str,
    ) -> Result<u64, BusError> {
        self.publish(|e, stamp| {
            e.stamp = stamp;
            e.sensor_time_ns = sensor_time_ns;
            e.kind = kind as u32;
            e.index = index;
            e.value = value;
            e.set_text(text);
        })
    }
}

/// A sample as a subscriber receives it.
pub type BusSample<T> = Sample<Ipc, T, Origin>;

/// Publisher instances a subscriber remembers (restarts and several live publishers).
const INSTANCES_KEPT: usize = 16;

/// What one subscriber has taken: the newest sequence number of each publisher instance.
///
/// iceoryx2 can hand a subscriber a sample again long after it took it: under load, the
/// practice supervisor and the recorder saw ground truth from minutes before (see
/// docs/ARCHITECTURE.md, "Each sample once"). Whatever the transport does, a consumer acts
/// on each sample once and in order.
#[derive(Debug, Default)]
pub struct Taken {
    newest: Vec<Origin>,
    /// Samples refused as already taken, older, or from a replaced publisher.
    pub refused: u64,
}

impl Taken {
    /// Whether a sample from `origin` is new to this subscriber; notes it if so.
    /// `one_source`: a newer instance replaces every older one (see [`Topic::ONE_SOURCE`]).
    pub fn admit(&mut self, origin: Origin, one_source: bool) -> bool {
        let newest_instance = self.newest.iter().map(|o| o.instance).max();
        let fresh = if one_source && newest_instance.is_some_and(|i| origin.instance < i) {
            false
        } else if let Some(known) = self
            .newest
            .iter_mut()
            .find(|o| o.instance == origin.instance)
        {
            let newer = origin.seq > known.seq;
            if newer {
                known.seq = origin.seq;
            }
            newer
        } else {
            if self.newest.len() == INSTANCES_KEPT
                && let Some(oldest) =
                    (0..self.newest.len()).min_by_key(|&i| self.newest[i].instance)
            {
                self.newest.swap_remove(oldest);
            }
            self.newest.push(origin);
            true
        };
        if !fresh {
            self.refused += 1;
        }
        fresh
    }
}

/// Receives `T`; its listener wakes a WaitSet when data arrives.
pub struct BusSubscriber<T: Topic> {
    subscriber: Subscriber<Ipc, T, Origin>,
    listener: Listener<Ipc>,
    taken: RefCell<Taken>,
}

impl<T: Topic> BusSubscriber<T> {
    /// The next sample in order, if any. A sample this subscriber has taken before, one
    /// older than the newest it has taken from its publisher, or one from a publisher that
    /// a newer one replaced (see [`Topic::ONE_SOURCE`]) is dropped with a warning.
    pub fn receive(&self) -> Result<Option<BusSample<T>>, BusError> {
        loop {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| fail("receive a sample", e))?
            else {
                return Ok(None);
            };
            let origin = *sample.user_header();
            let mut taken = self.taken.borrow_mut();
            if taken.admit(origin, T::ONE_SOURCE) {
                return Ok(Some(sample));
            }
            if taken.refused.is_power_of_two() {
                tracing::warn!(
                    topic = T::NAME,
                    instance = origin.instance,
                    seq = origin.seq,
                    refused = taken.refused,
                    "bus: refused a sample taken before, older than the newest taken, or from a replaced publisher"
                );
            }
        }
    }

    /// Samples refused so far (see [`BusSubscriber::receive`]).
    pub fn refused(&self) -> u64 {
        self.taken.borrow().refused
    }

    /// Consumes pending wake-ups; call after each WaitSet wake so it can sleep again.
    pub fn clear_events(&self) -> Result<(), BusError> {
        self.listener
            .try_wait(|_| {})
            .map(|_| ())
            .map_err(|e| fail("read events", e))
    }

    /// What a WaitSet waits on.
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Receives up to `max` samples in order, handing each to `f`; returns how many.
    ///
    /// A consumer of several busy topics takes turns with this rather than emptying one
    /// topic first: a subscriber must keep receiving, or iceoryx2 discards what a
    /// publisher sends it once its queue is full (and a subscriber that has not received
    /// since a publisher appeared loses that publisher's queued samples when it exits).
    pub fn take(&self, max: usize, mut f: impl FnMut(&BusSample<T>)) -> Result<usize, BusError> {
        let mut n = 0;
        while n < max
            && let Some(s) = self.receive()?
        {
            f(&s);
            n += 1;
        }
        Ok(n)
    }

    /// The newest pending sample, dropping older ones (for consumers of the latest state).
    pub fn latest(&self) -> Result<Option<BusSample<T>>, BusError> {
        let mut last = None;
        while let Some(s) = self.receive()? {
            last = Some(s);
        }
        Ok(last)
    }
}

/// Counts samples lost between publisher and subscriber, from gaps in each publisher
/// instance's sequence numbers.
#[derive(Debug, Default, Clone)]
pub struct GapCounter {
    last: std::collections::HashMap<u64, u64>,
    /// Samples missing from the streams seen so far.
    pub dropped: u64,
    /// Samples seen.
    pub received: u64,
}

impl GapCounter {
    /// Notes a sample (as [`BusSubscriber::receive`] hands them: once each, in order).
    pub fn observe<T: Topic>(&mut self, sample: &BusSample<T>) {
        self.received += 1;
        let Origin { instance, seq } = *sample.user_header();
        if let Some(last) = self.last.insert(instance, seq)
            && seq > last
        {
            self.dropped += seq - last - 1;
        }
    }
}

/// A process on the bus, as iceoryx2 sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    pub pid: Option<i32>,
    pub name: Option<String>,
    /// False for a process that died without cleaning up (its resources are stale until
    /// the next process joins the bus).
    pub alive: bool,
}

/// Every node on this machine's bus (all cars).
pub fn nodes() -> Result<Vec<NodeInfo>, BusError> {
    use iceoryx2::node::{NodeState, NodeView};
    let mut out = Vec::new();
    Node::<Ipc>::list(&Config::default(), |state| {
        let (details, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => (None, false),
        };
        out.push(NodeInfo {
            pid: details.as_ref().map(|d| d.process_id().value()),
            name: details.as_ref().map(|d| d.name().to_string()),
            alive,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| fail("list the bus's nodes", e))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    extern "C" fn ignore(_: nix::libc::c_int) {}

    /// A signal other than SIGINT or SIGTERM (SIGCONT after a SIGSTOP, here SIGUSR1 with a
    /// handler) cuts a wait short and must not read as a request to stop.
    #[test]
    fn a_signal_that_is_no_termination_request_does_not_stop_a_wait() {
        use nix::sys::signal::{SaFlags, SigAction, SigHandler, SigSet, Signal, sigaction};
        let action = SigAction::new(
            SigHandler::Handler(ignore),
            SaFlags::empty(),
            SigSet::empty(),
        );
        // SAFETY: the handler does nothing, so it is async-signal-safe.
        unsafe { sigaction(Signal::SIGUSR1, &action) }.unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = std::thread::spawn(move || {
            let car = format!("bus-test-{}", std::process::id());
            let bus = Bus::open(&car, "waiter").unwrap();
            let states = bus.subscriber::<VehicleState>().unwrap();
            let waitset = bus.waitset().unwrap();
            let _guard = attach(&waitset, [states.listener()]).unwrap();
            // SAFETY: pthread_self has no preconditions.
            tx.send(unsafe { nix::libc::pthread_self() }).unwrap();
            let woke = wait(&waitset, Duration::from_secs(5)).unwrap();
            let slept = bus.sleep(Duration::from_secs(5));
            (woke, slept, bus.termination_requested())
        });
        let thread = rx.recv().unwrap();
        for _ in 0..40 {
            std::thread::sleep(Duration::from_millis(50));
            if waiter.is_finished() {
                break;
            }
            // SAFETY: the thread is not joined yet, so its id is valid; the signal has a
            // handler. (It may have ended since the check: then nothing is delivered.)
            unsafe { nix::libc::pthread_kill(thread, nix::libc::SIGUSR1) };
        }
        let (woke, slept, terminate) = waiter.join().unwrap();
        assert_eq!(woke, Wake::Timeout);
        assert!(
            slept,
            "a signal cut the sleep short, not a termination request"
        );
        assert!(!terminate);
    }

    /// A subscriber that joins once the history is full gets all of it and the sample
    /// whose sending connected it: with a history as deep as the queue, iceoryx2 dropped
    /// that sample (an uplink restarted after 25 s of practice lost one step).
    #[test]
    fn a_late_subscriber_gets_the_whole_history_and_what_follows() {
        let car = format!("bus-history-{}", std::process::id());
        let bus = Bus::open(&car, "history").unwrap();
        let mut steps = bus.publisher::<StepRecord>().unwrap();
        let total = StepRecord::HISTORY as u64 + 40;
        for step in 0..total {
            steps.publish(|r, _| r.step = step).unwrap();
        }
        let late = bus.subscriber::<StepRecord>().unwrap();
        steps.publish(|r, _| r.step = total).unwrap();
        steps.publish(|r, _| r.step = total + 1).unwrap();
        let mut got = Vec::new();
        while let Some(sample) = late.receive().unwrap() {
            got.push(sample.payload().step);
        }
        let first = total - StepRecord::HISTORY as u64;
        assert_eq!(got, (first..=total + 1).collect::<Vec<_>>());
    }

    fn at(instance: u64, seq: u64) -> Origin {
        Origin { instance, seq }
    }

    #[test]
    fn a_sample_is_taken_once_and_never_after_a_newer_one() {
        let mut t = Taken::default();
        assert!(t.admit(at(10, 0), true));
        assert!(t.admit(at(10, 1), true));
        // Delivered again, or an older one: refused.
        assert!(!t.admit(at(10, 1), true));
        assert!(!t.admit(at(10, 0), true));
        // A gap is fine (dropped samples are the publisher's business).
        assert!(t.admit(at(10, 5), true));
        assert_eq!(t.refused, 2);
    }

    #[test]
    fn a_restarted_publisher_starts_over_and_replaces_the_old_one() {
        let mut t = Taken::default();
        assert!(t.admit(at(10, 500), true));
        assert!(t.admit(at(20, 0), true), "a new instance counts from 0");
        assert!(t.admit(at(20, 1), true));
        // What the replaced publisher still delivers is refused on a one-source topic...
        assert!(!t.admit(at(10, 501), true));
        // ...and taken where several publishers are live at once.
        let mut many = Taken::default();
        assert!(many.admit(at(10, 500), false));
        assert!(many.admit(at(20, 0), false));
        assert!(many.admit(at(10, 501), false));
        assert!(!many.admit(at(10, 501), false));
    }

    #[test]
    fn the_oldest_instance_is_forgotten_first() {
        let mut t = Taken::default();
        for i in 0..INSTANCES_KEPT as u64 + 4 {
            assert!(t.admit(at(100 + i, 7), false));
        }
        assert_eq!(t.newest.len(), INSTANCES_KEPT);
        let newest = 100 + INSTANCES_KEPT as u64 + 3;
        assert!(!t.admit(at(newest, 7), false), "the newest are kept");
    }
}
