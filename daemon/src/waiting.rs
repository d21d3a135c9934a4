//! How cbfd's processes wait on each other: spinning, or event-driven. Event-driven,
//! a responder (the controller, and the bench's raw `echo`) polls for
//! [`POLL_WINDOW`] after each answer before it sleeps on the state event, and a client
//! (the plant, the bench; `ControllerPorts::await_reply` in the services) polls as long for its reply
//! before it sleeps on the control event: in lockstep the other side's next message
//! usually comes within it and costs no wake-up. Both responders share [`Waiting`] so
//! the bench compares like with like.

use crate::wire::now_ns;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::ipc;
use std::time::Duration;

/// How long an event-driven process polls before it sleeps on an event.
pub const POLL_WINDOW: Duration = Duration::from_micros(30);

/// One poll's pause: a spin hint, or (event-driven) the core handed to whatever is
/// runnable here first: on two cores, three pollers otherwise take turns by the
/// scheduler's time slice.
pub fn pause(spin: bool) {
    if spin {
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}

/// The waiting half of a responder's loop: [`Waiting::wait`] before reading the
/// states, [`Waiting::answered`] after.
pub struct Waiting {
    spin: bool,
    last_answer_ns: u64,
}

impl Waiting {
    pub fn new(spin: bool) -> Self {
        Waiting {
            spin,
            last_answer_ns: 0,
        }
    }

    /// Sleeps on `states` unless spinning or within the poll window; wakes at least
    /// every 100 ms to see signals. Drains every pending event. Whether it slept.
    pub fn wait(&self, states: &Listener<ipc::Service>) -> bool {
        let sleep = !self.spin
            && now_ns().saturating_sub(self.last_answer_ns) > POLL_WINDOW.as_nanos() as u64;
        if sleep {
            let _ = states.timed_wait(|_| {}, Duration::from_millis(100));
        }
        sleep
    }

    /// After reading the states: whether any was answered.
    pub fn answered(&mut self, any: bool) {
        if any {
            self.last_answer_ns = now_ns();
        } else {
            pause(self.spin);
        }
    }
}
