//! How a responder (the controller, and the bench's raw [`echo`](crate::echo)) waits
//! for the next state: spinning, or event-driven. Event-driven, it polls for a short
//! while after each answer before it sleeps on the state event: a lockstep plant's
//! next state (or another plant's) usually comes within it and costs no wake-up.
//! The two responders share this so the bench compares like with like.

use crate::services::IpcListener;
use crate::wire::now_ns;
use std::time::Duration;

/// How long an event-driven responder polls after an answer.
pub const POLL_AFTER_ANSWER: Duration = Duration::from_micros(30);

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
    pub fn wait(&self, states: &IpcListener) -> bool {
        let sleep = !self.spin
            && now_ns().saturating_sub(self.last_answer_ns) > POLL_AFTER_ANSWER.as_nanos() as u64;
        if sleep {
            let _ = states.timed_wait(|_| {}, Duration::from_millis(100));
        }
        sleep
    }

    /// After reading the states: whether any was answered.
    pub fn answered(&mut self, any: bool) {
        if any {
            self.last_answer_ns = now_ns();
        } else if self.spin {
            std::hint::spin_loop();
        } else {
            // Polling, but a runnable plant gets the core first: on two cores, three
            // pollers otherwise take turns by the scheduler's time slice.
            std::thread::yield_now();
        }
    }
}
