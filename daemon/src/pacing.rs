//! How a plant paces each step with a controller in another process, whatever carries
//! the messages (iceoryx2 in [`crate::plant`], DDS in `cbfd-ros2`): the realtime grid
//! at `dt` and the deadline within the period, or lockstep, where a step waits for its
//! control, sending its state again every `resend` until it gives up. The one plant
//! loop's timing; each transport brings only its [`Exchange`].

use crate::signals;
use crate::wire::now_ns;
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clock {
    /// Absolute-time grid at `dt`.
    Realtime,
    /// The next step as soon as the control arrives: as fast as possible, deterministic.
    Lockstep,
}

impl Clock {
    pub fn as_str(&self) -> &'static str {
        match self {
            Clock::Realtime => "realtime",
            Clock::Lockstep => "lockstep",
        }
    }
}

impl std::str::FromStr for Clock {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [Clock::Realtime, Clock::Lockstep]
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| format!("unknown clock `{s}` (realtime, lockstep)"))
    }
}

/// One step's exchange with the controller, over one transport.
pub trait Exchange {
    type Reply;
    /// Sends the step's state (again, on a resend). `false`: waiting is pointless (the
    /// state could not be sent at all), and the step has no reply.
    fn send(&mut self) -> bool;
    /// Waits until `until_ns` (the monotonic clock of [`now_ns`]) for the reply.
    fn wait(&mut self, until_ns: u64) -> Option<Self::Reply>;
    /// Between two sends of one step: what the transport does to be found again.
    fn before_resend(&mut self) {}
}

/// When each step is due, and how long it waits for its control.
#[derive(Clone, Copy, Debug)]
pub struct Pacing {
    pub clock: Clock,
    pub period: Duration,
    /// Realtime: the share of the period the control may take.
    pub deadline_fraction: f64,
    /// Lockstep: how long one send waits before the state goes again.
    pub resend: Duration,
    /// Lockstep: how long a step waits in all before it has no reply.
    pub give_up: Duration,
    start_ns: u64,
    tick: u64,
}

/// A step that is due: how late it started, and until when it waits.
#[derive(Clone, Copy, Debug)]
pub struct Due {
    /// Realtime: how far after its grid time the step began (0 in lockstep).
    pub lateness_ns: i64,
    deadline_ns: u64,
}

impl Pacing {
    /// The grid starts now.
    pub fn new(
        clock: Clock,
        period: Duration,
        deadline_fraction: f64,
        resend: Duration,
        give_up: Duration,
    ) -> Pacing {
        Pacing {
            clock,
            period,
            deadline_fraction,
            resend,
            give_up,
            start_ns: now_ns(),
            tick: 0,
        }
    }

    /// Waits until the next step is due (realtime: its time on the grid; lockstep: now).
    pub fn next_step(&mut self) -> Due {
        let period = self.period.as_nanos() as u64;
        let due = match self.clock {
            Clock::Realtime => {
                let due = self.start_ns + self.tick * period;
                sleep_until(due);
                let lateness_ns = now_ns() as i64 - due as i64;
                Due {
                    lateness_ns,
                    deadline_ns: due + (period as f64 * self.deadline_fraction) as u64,
                }
            }
            Clock::Lockstep => Due {
                lateness_ns: 0,
                deadline_ns: now_ns() + self.give_up.as_nanos() as u64,
            },
        };
        self.tick += 1;
        due
    }

    /// Sends the state and waits for its reply: until the deadline (realtime), or
    /// sending again every `resend` until the give-up (lockstep). `None`: no reply in
    /// time, or a stop was asked for.
    pub fn exchange<E: Exchange>(&self, due: &Due, e: &mut E) -> Option<E::Reply> {
        // Lockstep resends keep to a grid from the step's start, so the loop's own time
        // does not stretch their period; a grid point already past is skipped.
        let resend = (self.resend.as_nanos() as u64).max(1);
        let start = due
            .deadline_ns
            .saturating_sub(self.give_up.as_nanos() as u64);
        loop {
            if !e.send() {
                return None;
            }
            let until = match self.clock {
                Clock::Realtime => due.deadline_ns,
                Clock::Lockstep => {
                    let next = start + (now_ns().saturating_sub(start) / resend + 1) * resend;
                    due.deadline_ns.min(next)
                }
            };
            if let Some(reply) = e.wait(until) {
                return Some(reply);
            }
            if now_ns() >= due.deadline_ns || signals::stop_requested() {
                return None;
            }
            e.before_resend();
        }
    }
}

/// Sleeps until `due` (monotonic ns): the kernel for all but the last 100 us, then a spin.
pub fn sleep_until(due: u64) {
    const SPIN_NS: u64 = 100_000;
    let now = now_ns();
    if due > now + SPIN_NS {
        std::thread::sleep(Duration::from_nanos(due - now - SPIN_NS));
    }
    while now_ns() < due {
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A transport whose reply comes on the `answer_on`-th send (never if 0).
    struct Counting {
        sends: usize,
        answer_on: usize,
    }

    impl Exchange for Counting {
        type Reply = usize;
        fn send(&mut self) -> bool {
            self.sends += 1;
            true
        }
        fn wait(&mut self, until_ns: u64) -> Option<usize> {
            if self.sends == self.answer_on {
                return Some(self.sends);
            }
            sleep_until(until_ns);
            None
        }
    }

    #[test]
    fn lockstep_sends_again_every_resend_until_it_gives_up() {
        let ms = Duration::from_millis;
        let mut p = Pacing::new(Clock::Lockstep, ms(10), 0.5, ms(5), ms(32));
        let due = p.next_step();
        let mut late = Counting {
            sends: 0,
            answer_on: 3,
        };
        assert_eq!(p.exchange(&due, &mut late), Some(3));
        // Before the step begins: the give-up counts from the step's start.
        let t0 = now_ns();
        let due = p.next_step();
        let mut never = Counting {
            sends: 0,
            answer_on: 0,
        };
        assert_eq!(p.exchange(&due, &mut never), None);
        // 32 ms at 5 ms a send: the seventh send's wait ends at the give-up.
        assert_eq!(never.sends, 7);
        assert!(now_ns() - t0 >= 32_000_000);
    }

    #[test]
    fn realtime_steps_keep_to_the_grid_and_wait_a_share_of_the_period() {
        let ms = Duration::from_millis;
        let t0 = now_ns();
        let mut p = Pacing::new(Clock::Realtime, ms(4), 0.5, ms(1), ms(100));
        for k in 0..5u64 {
            let due = p.next_step();
            assert!(now_ns() >= t0 + k * 4_000_000);
            assert!(due.lateness_ns >= 0);
            let mut never = Counting {
                sends: 0,
                answer_on: 0,
            };
            let sent = now_ns();
            assert_eq!(p.exchange(&due, &mut never), None);
            // One send, waited on until half the period past the grid time.
            assert_eq!(never.sends, 1);
            assert!(now_ns() >= sent.max(t0 + k * 4_000_000 + 2_000_000));
        }
    }
}
