//! A plant-side client in under 100 lines, against `cbfd-daemon`'s public API: it
//! asks a running controller for the control at one state and prints it, with the
//! round trip as this process measured it.
//!
//! ```text
//! cargo run --release -- controller --config config/water_vehicle.toml --instance myinst &
//! cargo run --release --example ask_controller -- myinst 8.5,8,0.3
//! ```

use cbfd_daemon::services::{self, ControllerPorts, Instance};
use cbfd_daemon::wire::{now_ns, ReplyError, StateMsg};
use std::time::{Duration, Instant};

/// This client's id: replies carry it back, so several clients can share a controller.
const CLIENT: u64 = 77;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let (Some(instance), Some(state)) = (args.next(), args.next()) else {
        anyhow::bail!("usage: ask_controller INSTANCE x1,x2,..");
    };
    let x: Vec<f64> = state
        .split(',')
        .map(|v| v.trim().parse())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("state `{state}`: {e}"))?;

    // The prefix of `CBFD_IOX_PREFIX`, if set: the domain the controller runs in.
    let inst = Instance::new(&instance)?;
    let node = inst.node("example-client")?;
    let ports = ControllerPorts::open(&inst, &node)?;

    // Episode 0 is for ad-hoc queries; a fresh sequence number per question. Until
    // the controller has seen this client's publisher it may miss the first ones:
    // ask again until it answers.
    let give_up = Instant::now() + Duration::from_secs(10);
    for seq in 1.. {
        let request = StateMsg::new(CLIENT, seq, 0, &x);
        let sent = request.stamp_ns;
        services::send(&ports.state, request)?;
        ports.state_event.notify()?;
        // Polls for 30 us, then sleeps on the control event, for up to 100 ms.
        if let Some(reply) = ports.await_reply(CLIENT, seq, now_ns() + 100_000_000, false) {
            let error = ReplyError::from_code(reply.error);
            if error != ReplyError::None {
                anyhow::bail!("the controller refused the state: {error:?}");
            }
            let u = &reply.u[..reply.m as usize];
            println!(
                "{}",
                serde_json::json!({
                    "u": u,
                    "status": reply.status,
                    "compute_ns": reply.compute_ns,
                    "round_trip_ns": now_ns() - sent,
                })
            );
            return Ok(());
        }
        if Instant::now() > give_up {
            anyhow::bail!("no controller answered on instance `{instance}`");
        }
    }
    unreachable!("the loop returns or bails")
}
