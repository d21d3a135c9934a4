//! The raw transport's responder, the bench's baseline: it opens the controller's
//! services with the same payloads and answers every state at once with an empty
//! control, computing and checking nothing. `cbfd bench` times its round trip beside
//! the real controller's, in the same run, so the difference is what cbfd adds over
//! iceoryx2 itself (decoding, checks, the policy, bookkeeping).

use crate::services::{self, topic, Instance, Pub, Sub};
use crate::signals;
use crate::waiting::Waiting;
use crate::wire::{ControlMsg, StateMsg};
use cbfd_core::policy::PolicyKind;

/// Runs until SIGINT/SIGTERM; spinning or event-driven, waiting as the controller
/// does ([`Waiting`]).
pub fn run(instance: &Instance, spin: bool) -> anyhow::Result<()> {
    signals::install();
    let node = instance.node("echo")?;
    let state_sub: Sub<StateMsg> = services::subscriber(instance, &node, topic::STATE)?;
    let control_pub: Pub<ControlMsg> = services::publisher(instance, &node, topic::CONTROL)?;
    let state_listener = services::listener(instance, &node, topic::STATE_EVENT)?;
    let control_notifier = services::notifier(instance, &node, topic::CONTROL_EVENT)?;
    let mut waiting = Waiting::new(spin);
    while !signals::stop_requested() {
        let _ = waiting.wait(&state_listener);
        let mut answered = false;
        while let Ok(Some(sample)) = state_sub.receive() {
            let reply = ControlMsg::reply_to(&sample, PolicyKind::Exact, 0);
            drop(sample);
            let _ = services::send(&control_pub, reply);
            answered = true;
        }
        if answered {
            let _ = control_notifier.notify();
        }
        waiting.answered(answered);
    }
    Ok(())
}
