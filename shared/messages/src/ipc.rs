//! Opening the stack's services: one node per process, dead-node clean-up at start, every
//! publish-subscribe topic with a wake-up event beside it, and the quality of service the
//! stack relies on (a slow subscriber never blocks a publisher).

use core::fmt::Debug;
use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::prelude::*;

use crate::Topic;

/// An error opening or using a service, naming it.
#[derive(Debug)]
pub struct IpcError {
    /// The iceoryx2 service (or node) involved.
    pub service: String,
    /// What failed.
    pub what: String,
}

impl core::fmt::Display for IpcError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "iceoryx2 service `{}`: {}", self.service, self.what)
    }
}

impl std::error::Error for IpcError {}

fn err(service: &str, what: impl core::fmt::Display) -> IpcError {
    IpcError { service: service.to_owned(), what: what.to_string() }
}

/// The process's node in stack `instance`.
pub struct Stack {
    node: Node<ipc::Service>,
    instance: String,
}

/// Subscriber buffer of the per-tick control topics (setpoints, feedback, contacts): the
/// samples a slow reader may fall behind before the oldest are overwritten (and counted as
/// lost by the reader). The other topics' are smaller ([`Topic::buffer`]).
pub const BUFFER: usize = 4096;

/// Largest subscriber buffer of an observed topic (0.5 s of setpoints at 2 kHz; the slower
/// topics keep their own, smaller one): an observer that falls further behind loses the
/// oldest samples, counted by its own sequence checks.
pub const OBSERVER_BUFFER: usize = 1024;

/// Observers one observed topic serves at once (`top`, `run`'s summary, a bench, telemetry,
/// a raw subscriber). One more is refused with an error naming the service.
pub const MAX_OBSERVERS: usize = 16;

impl Stack {
    /// Creates the node `process` of stack `instance`, first removing what dead processes
    /// left behind.
    pub fn open(instance: &str, process: &str) -> Result<Self, IpcError> {
        Self::open_with(instance, process, true)
    }

    /// Like [`Stack::open`]; `cleanup` false leaves dead nodes alone (for short-lived
    /// clients, which should not race a starting stack's own clean-up).
    pub fn open_with(instance: &str, process: &str, cleanup: bool) -> Result<Self, IpcError> {
        crate::check_instance(instance).map_err(|e| err(instance, e))?;
        quiet_iceoryx2();
        if cleanup {
            let _ = Node::<ipc::Service>::try_cleanup_dead_nodes(Config::global_config());
        }
        let name = format!("wavecrab-{instance}-{process}");
        let node_name = NodeName::new(&name).map_err(|e| err(&name, format!("bad node name: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| err(&name, format!("cannot create node: {e:?}")))?;
        Ok(Self { node, instance: instance.to_owned() })
    }

    /// The instance name.
    pub fn instance(&self) -> &str {
        &self.instance
    }

    fn event(&self, topic: Topic) -> Result<PortFactoryEvent, IpcError> {
        let name = topic.wakeup(&self.instance);
        let sn: ServiceName = name.as_str().try_into().map_err(|e| err(&name, format!("bad name: {e:?}")))?;
        // A listener that joins is connected by the next notify, inside a tick: only the
        // declared readers may listen (see [`Topic::reader_slots`]).
        self.node
            .service_builder(&sn)
            .event()
            .max_notifiers(8)
            .max_listeners(topic.reader_slots())
            .open_or_create()
            .map_err(|e| err(&name, format!("cannot open: {e:?}")))
    }

    fn pubsub<T: Debug + Copy + Default + ZeroCopySend + 'static>(
        &self,
        topic: Topic,
    ) -> Result<PortFactoryPubSub<T>, IpcError> {
        // Only the declared readers have a place: a reader that joins is connected by the
        // publisher's next send, inside a control tick (iceoryx2 0.9.3 updates connections
        // in every send), so observers read the logger's relay instead ([`Stack::observer`]).
        self.pubsub_named(&topic.service(&self.instance), topic.reader_slots(), topic.buffer(), topic.publishers())
    }

    fn pubsub_named<T: Debug + Copy + Default + ZeroCopySend + 'static>(
        &self,
        name: &str,
        max_subscribers: usize,
        buffer: usize,
        max_publishers: usize,
    ) -> Result<PortFactoryPubSub<T>, IpcError> {
        let name = name.to_owned();
        let sn: ServiceName = name.as_str().try_into().map_err(|e| err(&name, format!("bad name: {e:?}")))?;
        let mut attempt = 0;
        loop {
            let r = self
                .node
                .service_builder(&sn)
                .publish_subscribe::<T>()
                .enable_safe_overflow(true)
                .subscriber_max_buffer_size(buffer)
                .history_size(0)
                .max_publishers(max_publishers)
                .max_subscribers(max_subscribers)
                .max_nodes(MAX_OBSERVERS + 8)
                .open_or_create();
            match r {
                Ok(s) => return Ok(s),
                Err(e) if attempt < 20 => {
                    // A process that just died may still hold its place: clean up and retry.
                    let _ = e;
                    attempt += 1;
                    let _ = Node::<ipc::Service>::try_cleanup_dead_nodes(Config::global_config());
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(e) => {
                    return Err(err(
                        &name,
                        format!("cannot open or create (payload {}): {e:?}", core::any::type_name::<T>()),
                    ))
                }
            }
        }
    }

    /// A publisher on `topic`, with the notifier that wakes its readers.
    pub fn publisher<T: crate::Payload>(&self, topic: Topic) -> Result<Pub<T>, IpcError> {
        let name = topic.service(&self.instance);
        let publisher = self
            .pubsub::<T>(topic)?
            .publisher_builder()
            .create()
            .map_err(|e| err(&name, format!("cannot create publisher: {e:?}")))?;
        let notifier = self
            .event(topic)?
            .notifier_builder()
            .create()
            .map_err(|e| err(&name, format!("cannot create notifier: {e:?}")))?;
        Ok(Pub { publisher, notifier, name })
    }

    /// A subscriber on `topic`, with the listener its publishers wake: for the one topic a
    /// process blocks on. Its wake-ups must be consumed with [`Sub::wait`].
    pub fn subscriber<T: Debug + Copy + Default + ZeroCopySend + 'static>(
        &self,
        topic: Topic,
    ) -> Result<Sub<T>, IpcError> {
        let mut sub = self.polled_subscriber::<T>(topic)?;
        let listener = self
            .event(topic)?
            .listener_builder()
            .create()
            .map_err(|e| err(&sub.name, format!("cannot create listener: {e:?}")))?;
        sub.listener = Some(listener);
        Ok(sub)
    }

    /// A subscriber on `topic` that is only polled (no wake-ups). For the stack's declared
    /// readers only (the processes [`Topic::readers`] names); anything else is an observer.
    pub fn polled_subscriber<T: Debug + Copy + Default + ZeroCopySend + 'static>(
        &self,
        topic: Topic,
    ) -> Result<Sub<T>, IpcError> {
        let name = topic.service(&self.instance);
        let service = self.pubsub::<T>(topic)?;
        let mut attempt = 0;
        let subscriber = loop {
            match service.subscriber_builder().create() {
                Ok(s) => break s,
                // A reader that was killed still holds its place until its node is cleaned up.
                Err(SubscriberCreateError::ExceedsMaxSupportedSubscribers) if attempt < 20 => {
                    attempt += 1;
                    let _ = Node::<ipc::Service>::try_cleanup_dead_nodes(Config::global_config());
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(SubscriberCreateError::ExceedsMaxSupportedSubscribers) => {
                    return Err(err(
                        &name,
                        format!(
                            "all {} reader places are taken (they are the stack's: {}); an observer reads `{}` instead",
                            topic.reader_slots(),
                            topic.readers().join(", "),
                            topic.observed(&self.instance)
                        ),
                    ))
                }
                Err(e) => return Err(err(&name, format!("cannot create subscriber: {e:?}"))),
            }
        };
        Ok(Sub { subscriber, listener: None, name })
    }

    /// An observer of `topic`: a polled subscriber on the copy the logger relays, outside
    /// every control loop (joining or leaving costs the loops nothing). The samples keep
    /// their publication stamps; they arrive a logger iteration later (≤ 5 ms), and only
    /// while the logger runs.
    pub fn observer<T: Debug + Copy + Default + ZeroCopySend + 'static>(
        &self,
        topic: Topic,
    ) -> Result<Sub<T>, IpcError> {
        let name = topic.observed(&self.instance);
        let subscriber = self
            .pubsub_named::<T>(&name, MAX_OBSERVERS, topic.buffer().min(OBSERVER_BUFFER), 2)?
            .subscriber_builder()
            .create()
            .map_err(|e| match e {
                SubscriberCreateError::ExceedsMaxSupportedSubscribers => {
                    err(&name, format!("{MAX_OBSERVERS} observers are reading it already"))
                }
                e => err(&name, format!("cannot create subscriber: {e:?}")),
            })?;
        Ok(Sub { subscriber, listener: None, name })
    }

    /// The logger's relay of `topic` to its observers ([`Stack::observer`]).
    pub fn relay<T: crate::Payload>(&self, topic: Topic) -> Result<Relay<T>, IpcError> {
        let name = topic.observed(&self.instance);
        let service = self.pubsub_named::<T>(&name, MAX_OBSERVERS, topic.buffer().min(OBSERVER_BUFFER), 2)?;
        let publisher =
            service.publisher_builder().create().map_err(|e| err(&name, format!("cannot create publisher: {e:?}")))?;
        Ok(Relay { publisher, service, name })
    }

    /// The underlying node (for request-response services).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

type PortFactoryEvent = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;
type PortFactoryPubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;

/// A publisher and its wake-up notifier.
pub struct Pub<T: crate::Payload> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    name: String,
}

impl<T: crate::Payload> Pub<T> {
    /// Sends a copy of `value`, stamped with its publication time, into shared memory and
    /// wakes the readers. Allocation-free.
    pub fn send(&self, value: &T) -> Result<(), IpcError> {
        self.send_stamped(value).map(|_| ())
    }

    /// [`Pub::send`], returning the copy as sent (with its stamp).
    pub fn send_stamped(&self, value: &T) -> Result<T, IpcError> {
        let sample = self.publisher.loan_uninit().map_err(|e| err(&self.name, format!("loan failed: {e:?}")))?;
        let mut v = *value;
        v.set_publish_mono_ns(crate::mono_ns());
        let sample = sample.write_payload(v);
        sample.send().map_err(|e| err(&self.name, format!("send failed: {e:?}")))?;
        self.notifier.notify().map_err(|e| err(&self.name, format!("notify failed: {e:?}")))?;
        Ok(v)
    }

    /// Connects to readers that joined since the last call (a restarted process): maps
    /// their shared memory, which allocates. A real-time loop calls it at a point of its own
    /// choosing, so that [`Pub::send`] finds nothing new to connect; cheap when nothing
    /// changed.
    pub fn update_connections(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher.update_connections().map_err(|e| err(&self.name, format!("connection update failed: {e:?}")))?;
        self.notifier.update_connections().map_err(|e| err(&self.name, format!("connection update failed: {e:?}")))
    }

    /// Service name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

/// A relay of one topic to its observers (the logger's): forwards samples unchanged,
/// publication stamp included, and wakes nobody (observers poll).
pub struct Relay<T: crate::Payload> {
    publisher: Publisher<ipc::Service, T, ()>,
    service: PortFactoryPubSub<T>,
    name: String,
}

impl<T: crate::Payload> Relay<T> {
    /// Forwards `value` as it was published, if anybody observes the topic (the logger
    /// spends nothing on a topic nobody watches). An observer that joined is connected here.
    pub fn forward(&self, value: &T) -> Result<(), IpcError> {
        use iceoryx2::service::port_factory::PortFactory as _;
        if self.service.dynamic_config().number_of_subscribers() == 0 {
            return Ok(());
        }
        let sample = self.publisher.loan_uninit().map_err(|e| err(&self.name, format!("loan failed: {e:?}")))?;
        sample.write_payload(*value).send().map_err(|e| err(&self.name, format!("send failed: {e:?}")))?;
        Ok(())
    }

    /// Service name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl<T: crate::Payload> Port for Relay<T> {
    fn update_connections(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher.update_connections().map_err(|e| err(&self.name, format!("connection update failed: {e:?}")))
    }
}

/// A subscriber and its wake-up listener.
pub struct Sub<T: Debug + Copy + Default + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Option<Listener<ipc::Service>>,
    name: String,
}

/// A port that connects to peers that joined or restarted ([`Pub`], [`Sub`]).
pub trait Port {
    /// Connects to peers that joined since the last call.
    fn update_connections(&self) -> Result<(), IpcError>;
}

impl<T: crate::Payload> Port for Pub<T> {
    fn update_connections(&self) -> Result<(), IpcError> {
        Pub::update_connections(self)
    }
}

impl<T: Debug + Copy + Default + ZeroCopySend + 'static> Port for Sub<T> {
    fn update_connections(&self) -> Result<(), IpcError> {
        Sub::update_connections(self)
    }
}

/// A control loop's housekeeping step, before a tick's work: connects every port to peers
/// that joined or restarted (which maps their shared memory and allocates; counted apart from
/// the loop's own allocations), so that the tick's sends and receives find nothing new to
/// connect. Returns how long it took, ns.
pub fn reconnect(ports: &[&dyn Port]) -> Result<u64, IpcError> {
    let t0 = crate::mono_ns();
    wavecrab_rt::alloc_count::housekeeping(|| ports.iter().try_for_each(|p| p.update_connections()))?;
    Ok(crate::mono_ns() - t0)
}

impl<T: Debug + Copy + Default + ZeroCopySend + 'static> Sub<T> {
    /// Connects to writers that joined since the last call (see [`Pub::update_connections`]).
    pub fn update_connections(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.subscriber.update_connections().map_err(|e| err(&self.name, format!("connection update failed: {e:?}")))
    }

    /// The next sample, copied out of shared memory, if one is there.
    pub fn try_recv(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(err(&self.name, format!("receive failed: {e:?}"))),
        }
    }

    /// Blocks until a publisher wakes this reader or `timeout` passes (wake-ups are
    /// coalesced: drain with [`Sub::try_recv`] afterwards). A polled subscriber sleeps for
    /// `timeout`. A wait cut short (a signal) returns early; the caller checks its stop flag.
    pub fn wait(&self, timeout: Duration) -> Result<(), IpcError> {
        match &self.listener {
            Some(l) => {
                // Block in ppoll() on the listener's descriptor, then take the wake-ups without
                // blocking: iceoryx2 0.9.3's own timed waits allocate on every call, these
                // two steps do not.
                // SAFETY: the descriptor stays owned by the listener, which outlives this
                // call; it is only polled, never closed.
                let fd = unsafe { l.file_descriptor().native_handle() };
                let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
                let ts = libc::timespec {
                    tv_sec: timeout.as_secs() as libc::time_t,
                    tv_nsec: timeout.subsec_nanos() as libc::c_long,
                };
                // SAFETY: one valid pollfd, a valid timespec, no signal mask.
                let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
                if rc > 0 {
                    while let Ok(Some(_)) = l.try_wait_one() {}
                } else if rc < 0 {
                    // Interrupted (a signal): the caller checks its stop flag; do not spin.
                    std::thread::sleep(Duration::from_millis(1));
                }
                Ok(())
            }
            None => {
                std::thread::sleep(timeout);
                Ok(())
            }
        }
    }

    /// Service name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

/// iceoryx2 reports through its own logger (its default configuration file, missing by
/// design, is a warning there): only its errors are shown, unless `IOX2_LOG_LEVEL` asks for
/// more. The stack reports what matters itself. [`Stack::open`] calls it; a process that
/// uses iceoryx2 directly calls it first.
pub fn quiet_iceoryx2() {
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
}

/// The nodes of stack `instance` registered with iceoryx2: `(name, alive)`. Dead ones are
/// what a killed process left behind (removed by the next [`Stack::open`]).
pub fn nodes_of(instance: &str) -> Vec<(String, bool)> {
    stack_nodes(instance).into_iter().map(|(name, alive, _)| (name, alive)).collect()
}

/// The directories under the iceoryx2 root that hold the nodes of stack `instance`, alive or
/// dead. A killed process's directory is removed with its dead node by the next
/// [`Stack::open`].
pub fn node_dirs_of(instance: &str) -> Vec<std::path::PathBuf> {
    let root = std::path::PathBuf::from(String::from_utf8_lossy(&Config::global_config().global.node_dir()).as_ref());
    stack_nodes(instance).into_iter().filter_map(|(_, _, id)| Some(root.join(id?.to_string()))).collect()
}

/// `(name, alive, id)` of each node of stack `instance`. The id is the one its directory is
/// named by (iceoryx2 prints it in hexadecimal and names the directory in decimal).
fn stack_nodes(instance: &str) -> Vec<(String, bool, Option<u128>)> {
    quiet_iceoryx2();
    let prefix = format!("wavecrab-{instance}-");
    let mut out = Vec::new();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        let (alive, details) = match &state {
            NodeState::Alive(v) => (true, v.details().clone()),
            NodeState::Dead(v) => (false, v.details().clone()),
            _ => (false, None),
        };
        if let Some(d) = details {
            let name = d.name().as_str().to_owned();
            if name.starts_with(&prefix) {
                out.push((name, alive, u128::from_str_radix(&state.node_id().to_string(), 16).ok()));
            }
        }
        CallbackProgression::Continue
    });
    out
}

/// Sends an operator command to the coordinator of `instance` and waits up to `timeout`
/// for its reply.
pub fn command(instance: &str, cmd: crate::Command, timeout: Duration) -> Result<crate::CommandReply, IpcError> {
    let stack = Stack::open_with(instance, &format!("ctl-{}", std::process::id()), false)?;
    let name = Topic::Commands.service(instance);
    let sn: ServiceName = name.as_str().try_into().map_err(|e| err(&name, format!("bad name: {e:?}")))?;
    let service = stack
        .node
        .service_builder(&sn)
        .request_response::<crate::Command, crate::CommandReply>()
        .open()
        .map_err(|e| err(&name, format!("no coordinator serves it (is the stack running?): {e:?}")))?;
    let client = service.client_builder().create().map_err(|e| err(&name, format!("cannot create client: {e:?}")))?;
    let pending = client.send_copy(cmd).map_err(|e| err(&name, format!("send failed: {e:?}")))?;
    let start = std::time::Instant::now();
    while start.elapsed() < timeout {
        if let Some(r) = pending.receive().map_err(|e| err(&name, format!("receive failed: {e:?}")))? {
            return Ok(*r.payload());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Err(err(&name, format!("no reply within {timeout:?}")))
}
