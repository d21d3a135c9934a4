//! Service names under an instance namespace, and the one place each service's
//! quality of service is set (every opener must ask for the same).

use crate::wire::*;
use anyhow::{anyhow, Context};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use std::fmt::Debug;

pub type Svc = ipc::Service;
pub type Pub<T> = Publisher<Svc, T, ()>;
pub type Sub<T> = Subscriber<Svc, T, ()>;
pub type IpcNode = Node<Svc>;
pub type IpcNotifier = Notifier<Svc>;
pub type IpcListener = Listener<Svc>;

/// Environment variable that sets iceoryx2's `global.prefix` (tests give each run its own).
pub const PREFIX_ENV: &str = "CBFD_IOX_PREFIX";

/// cbfd's own iceoryx2 domain: the prefix of every file it keeps in shared memory, so
/// that cbfd never lists, cleans or joins another application's domain (iceoryx2's
/// default, `iox2_`, is shared by every application that keeps it).
pub const DEFAULT_PREFIX: &str = "cbfd_";

/// One deployment of cbfd: its service namespace and iceoryx2 configuration.
#[derive(Clone, Debug)]
pub struct Instance {
    pub name: String,
    pub config: Config,
}

impl Instance {
    /// `name` must be a plain word (letters, digits, `-`, `_`); the iceoryx2 prefix
    /// comes from `CBFD_IOX_PREFIX` when set, else it is [`DEFAULT_PREFIX`].
    pub fn new(name: &str) -> anyhow::Result<Self> {
        Self::with_prefix(name, std::env::var(PREFIX_ENV).ok().as_deref())
    }

    /// As [`Instance::new`], with the iceoryx2 prefix given (`None`: [`DEFAULT_PREFIX`]).
    pub fn with_prefix(name: &str, prefix: Option<&str>) -> anyhow::Result<Self> {
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            anyhow::bail!("argument `--instance`: `{name}` must be letters, digits, '-' or '_'");
        }
        let prefix = prefix.unwrap_or(DEFAULT_PREFIX);
        let mut config = Config::default();
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| anyhow!("{PREFIX_ENV}=`{prefix}` is not a valid prefix: {e:?}"))?;
        Ok(Instance {
            name: name.to_string(),
            config,
        })
    }

    /// A node for `role`, with iceoryx2's own signal handling off (ctrlc owns signals).
    pub fn node(&self, role: &str) -> anyhow::Result<Node<Svc>> {
        let name = NodeName::new(&format!("cbfd-{}-{role}", self.name))
            .map_err(|e| anyhow!("node name: {e:?}"))?;
        NodeBuilder::new()
            .name(&name)
            .config(&self.config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| anyhow!("creating iceoryx2 node `{role}`: {e:?}"))
    }

    pub fn service_name(&self, topic: &str) -> anyhow::Result<ServiceName> {
        ServiceName::new(&format!("cbfd/{}/{topic}", self.name))
            .map_err(|e| anyhow!("service name `{topic}`: {e:?}"))
    }

    /// Removes the resources of dead nodes of this domain (after a crash). Returns
    /// how many dead nodes were cleaned.
    pub fn remove_stale_resources(&self) -> usize {
        let mut cleaned = 0;
        let _ = Node::<Svc>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                if view.try_remove_stale_resources().is_ok() {
                    cleaned += 1;
                }
            }
            CallbackProgression::Continue
        });
        cleaned
    }
}

/// The topics of one instance.
pub mod topic {
    pub const STATE: &str = "state";
    pub const CONTROL: &str = "control";
    pub const STATE_EVENT: &str = "state-event";
    pub const CONTROL_EVENT: &str = "control-event";
    pub const TELEMETRY: &str = "telemetry";
    pub const EPISODES: &str = "episodes";
    pub const EPISODE_EVENT: &str = "episode-event";
    pub const PLANT_COMMAND: &str = "plant-command";
    pub const PLANT_COMMAND_EVENT: &str = "plant-command-event";
    pub const CONTROLLER_COMMAND: &str = "controller-command";
    pub const CONTROLLER_STATUS: &str = "controller-status";
    pub const DAGGER_PROGRESS: &str = "dagger-progress";

    /// Plant `index`'s own service of `base` (commands, telemetry): `base` itself for
    /// the first plant, so one plant is named as it always was.
    pub fn of_plant(base: &str, index: usize) -> String {
        if index == 0 {
            base.to_string()
        } else {
            format!("{base}-plant{index}")
        }
    }

    /// Controller `index`'s own service of `base` (states, controls and their
    /// events, `up --controllers M`): `base` itself for the first controller.
    pub fn of_controller(base: &str, index: usize) -> String {
        if index == 0 {
            base.to_string()
        } else {
            format!("{base}-controller{index}")
        }
    }
}

/// Telemetry buffers this many steps per subscriber before the oldest is overwritten.
pub const TELEMETRY_BUFFER: usize = 8192;

fn pubsub<T: Debug + ZeroCopySend + 'static>(
    inst: &Instance,
    node: &Node<Svc>,
    topic: &str,
    buffer: usize,
) -> anyhow::Result<publish_subscribe::PortFactory<Svc, T, ()>> {
    node.service_builder(&inst.service_name(topic)?)
        .publish_subscribe::<T>()
        // A slow or absent subscriber loses its oldest samples; it never blocks a publisher.
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(buffer)
        .history_size(history_of(topic))
        .max_publishers(8)
        .max_subscribers(16)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| {
            anyhow!(
                "opening service `{topic}` of instance `{}`: {e:?}",
                inst.name
            )
        })
}

fn event_service(
    inst: &Instance,
    node: &Node<Svc>,
    topic: &str,
) -> anyhow::Result<event::PortFactory<Svc>> {
    node.service_builder(&inst.service_name(topic)?)
        .event()
        .max_notifiers(16)
        .max_listeners(16)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| anyhow!("opening event `{topic}` of instance `{}`: {e:?}", inst.name))
}

/// A publisher on `topic`.
pub fn publisher<T: Debug + ZeroCopySend + 'static>(
    inst: &Instance,
    node: &Node<Svc>,
    topic: &str,
) -> anyhow::Result<Pub<T>> {
    let buffer = buffer_of(topic);
    pubsub::<T>(inst, node, topic, buffer)?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("publisher on `{topic}`: {e:?}"))
}

/// A subscriber on `topic`.
pub fn subscriber<T: Debug + ZeroCopySend + 'static>(
    inst: &Instance,
    node: &Node<Svc>,
    topic: &str,
) -> anyhow::Result<Sub<T>> {
    let buffer = buffer_of(topic);
    pubsub::<T>(inst, node, topic, buffer)?
        .subscriber_builder()
        .buffer_size(buffer)
        .history_request(history_of(topic))
        .create()
        .map_err(|e| anyhow!("subscriber on `{topic}`: {e:?}"))
}

/// Late joiners (a restarted controller) replay the last episode announcements.
fn history_of(topic: &str) -> usize {
    if topic == topic::EPISODES {
        16
    } else {
        0
    }
}

fn buffer_of(topic: &str) -> usize {
    match topic {
        t if t.starts_with(topic::TELEMETRY) => TELEMETRY_BUFFER,
        topic::EPISODES => 256,
        // Every plant of `up --plants N` sees every reply: room for the others' while
        // it is descheduled (a lost reply is recovered by resending, but costs a timeout).
        t if t == topic::CONTROL || t.starts_with(&format!("{}-controller", topic::CONTROL)) => 256,
        _ => 16,
    }
}

/// How many subscribers `topic` has right now (a peer is listening once it counts).
pub fn subscriber_count<T: Debug + ZeroCopySend + 'static>(
    inst: &Instance,
    node: &Node<Svc>,
    topic: &str,
) -> anyhow::Result<usize> {
    use iceoryx2::service::port_factory::PortFactory;
    Ok(pubsub::<T>(inst, node, topic, buffer_of(topic))?
        .dynamic_config()
        .number_of_subscribers())
}

pub fn notifier(inst: &Instance, node: &Node<Svc>, topic: &str) -> anyhow::Result<Notifier<Svc>> {
    event_service(inst, node, topic)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("notifier on `{topic}`: {e:?}"))
}

pub fn listener(inst: &Instance, node: &Node<Svc>, topic: &str) -> anyhow::Result<Listener<Svc>> {
    event_service(inst, node, topic)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("listener on `{topic}`: {e:?}"))
}

/// Sends one value by copy.
pub fn send<T: Debug + ZeroCopySend + Copy>(p: &Pub<T>, v: T) -> anyhow::Result<()> {
    p.send_copy(v).map(|_| ()).context("iceoryx2 send")
}

/// The ports every client of a running controller needs.
pub struct ControllerPorts {
    pub state: Pub<StateMsg>,
    pub state_event: Notifier<Svc>,
    pub control: Sub<ControlMsg>,
    pub control_event: Listener<Svc>,
}

impl ControllerPorts {
    /// The first (or only) controller's.
    pub fn open(inst: &Instance, node: &Node<Svc>) -> anyhow::Result<Self> {
        Self::open_for(inst, node, 0)
    }

    /// Waits for the reply to `client`'s request `seq` (other replies are skipped)
    /// until `deadline_ns` (monotonic) or a stop signal. Spinning, or event-driven: it
    /// polls for [`crate::waiting::POLL_WINDOW`] before it sleeps on the control event,
    /// so a reply within the window costs no wake-up.
    pub fn await_reply(
        &self,
        client: u64,
        seq: u64,
        deadline_ns: u64,
        spin: bool,
    ) -> Option<ControlMsg> {
        let poll_until = now_ns() + crate::waiting::POLL_WINDOW.as_nanos() as u64;
        loop {
            while let Ok(Some(sample)) = self.control.receive() {
                if sample.client == client && sample.seq == seq {
                    return Some(*sample);
                }
            }
            let now = now_ns();
            if now >= deadline_ns || crate::signals::stop_requested() {
                return None;
            }
            if spin || now < poll_until {
                crate::waiting::pause(spin);
            } else {
                let left = std::time::Duration::from_nanos(deadline_ns - now);
                let _ = self
                    .control_event
                    .timed_wait(|_| {}, left.min(std::time::Duration::from_millis(100)));
            }
        }
    }

    /// Controller `index`'s of `up --controllers M`.
    pub fn open_for(inst: &Instance, node: &Node<Svc>, index: usize) -> anyhow::Result<Self> {
        let of = |base| topic::of_controller(base, index);
        Ok(ControllerPorts {
            state: publisher(inst, node, &of(topic::STATE))?,
            state_event: notifier(inst, node, &of(topic::STATE_EVENT))?,
            control: subscriber(inst, node, &of(topic::CONTROL))?,
            control_event: listener(inst, node, &of(topic::CONTROL_EVENT))?,
        })
    }
}
