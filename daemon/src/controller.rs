//! `cbfd controller`: answers each state with a control. Event-driven by default
//! (it sleeps on an iceoryx2 listener: near-zero CPU when idle), or `--spin` for the
//! lowest latency. Bad requests get an error reply; the policy can be swapped while
//! running through the command service.

use crate::services::{self, topic, Instance, Pub, Sub};
use crate::signals;
use crate::waiting::Waiting;
use crate::wire::*;
use cbfd_core::policy::{Policy, PolicyKind};
use cbfd_core::Model;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Builds a policy from its kind, a weights path and beta (for `mix`): at start and
/// on every swap command. The caller closes over the model.
pub type PolicyFactory = dyn Fn(PolicyKind, Option<&Path>, f64) -> anyhow::Result<Box<dyn Policy>>;

pub struct ControllerOptions {
    pub instance: Instance,
    pub model: Arc<Model>,
    pub policy: PolicyKind,
    pub weights: Option<PathBuf>,
    pub beta: f64,
    pub spin: bool,
    /// Which controller of `up --controllers M` this is: its own state and control
    /// services ([`topic::of_controller`]); commands reach every controller.
    pub index: usize,
    /// States with an entry beyond this magnitude are refused.
    pub state_limit: f64,
}

struct Active {
    kind: PolicyKind,
    policy: Box<dyn Policy>,
}

/// Runs until SIGINT/SIGTERM or a shutdown command.
pub fn run(opts: ControllerOptions, factory: &PolicyFactory) -> anyhow::Result<()> {
    signals::install();
    let inst = &opts.instance;
    let sc = opts.model.clone();
    let mut active = Active {
        kind: opts.policy,
        policy: factory(opts.policy, opts.weights.as_deref(), opts.beta)?,
    };
    let node = inst.node("controller")?;
    let of = |base| topic::of_controller(base, opts.index);
    let state_sub: Sub<StateMsg> = services::subscriber(inst, &node, &of(topic::STATE))?;
    let control_pub: Pub<ControlMsg> = services::publisher(inst, &node, &of(topic::CONTROL))?;
    let state_listener = services::listener(inst, &node, &of(topic::STATE_EVENT))?;
    let control_notifier = services::notifier(inst, &node, &of(topic::CONTROL_EVENT))?;
    let episodes: Sub<EpisodeMsg> = services::subscriber(inst, &node, topic::EPISODES)?;
    let commands: Sub<ControllerCommand> =
        services::subscriber(inst, &node, topic::CONTROLLER_COMMAND)?;
    let status_pub: Pub<ControllerStatus> =
        services::publisher(inst, &node, topic::CONTROLLER_STATUS)?;

    // The episodes running now, one per plant (`up --plants N`): a handful, so a
    // list; the hot path looks it up once per state.
    let mut running: Vec<u64> = Vec::new();
    // Per client: the last sequence number answered, and that answer (sent again when
    // the same state comes again: a strict plant resends when a reply was lost).
    let mut last: LastAnswers = Vec::new();
    let mut status_seq = 0u64;
    let n = sc.system.n();
    let m = sc.system.m();
    eprintln!(
        "[controller] instance `{}`, policy {}, {}",
        inst.name,
        active.kind,
        if opts.spin {
            "spinning"
        } else {
            "event-driven"
        }
    );
    let drain_episodes = |running: &mut Vec<u64>| {
        while let Ok(Some(ep)) = episodes.receive() {
            running.retain(|&e| e != ep.episode);
            if ep.end == 0 {
                running.push(ep.episode);
            }
        }
    };
    let mut waiting = Waiting::new(opts.spin);
    let mut idle_polls = 0u32;
    loop {
        if signals::stop_requested() {
            break;
        }
        let slept = waiting.wait(&state_listener);
        // The hot path reads the states only: commands and episode announcements are
        // read after a sleep, every 1024 idle polls, and on one poll in 64 that brings
        // a state (a client waits for a swap's status before it relies on the swap).
        let first = state_sub.receive().ok().flatten().map(|s| *s);
        idle_polls = idle_polls.wrapping_add(1);
        if first.is_none() && !slept && !idle_polls.is_multiple_of(1024) {
            waiting.answered(false);
            continue;
        }
        let read_commands = first.is_none() || idle_polls.is_multiple_of(64);
        while let Some(cmd) = read_commands
            .then(|| commands.receive().ok().flatten())
            .flatten()
        {
            let cmd = *cmd;
            if cmd.kind == controller_command::SHUTDOWN {
                signals::request_stop();
                continue;
            }
            status_seq += 1;
            let mut st = swap_policy(&cmd, status_seq, &mut active, factory);
            st.controller = opts.index as u32;
            let _ = services::send(&status_pub, st);
        }
        // A state of an episode not known to run has the announcements read at once
        // (below); ends wait for this (an ended episode's late state may be answered
        // until then).
        if read_commands {
            drain_episodes(&mut running);
        }
        let mut next = first;
        let mut answered = false;
        while let Some(req) = next {
            // A plant announces its episode before its first state, but with several
            // plants the announcement may land between the drain above and this state.
            if req.episode != 0 && !running.contains(&req.episode) {
                drain_episodes(&mut running);
            }
            let reply = answer(&req, &mut active, &running, &mut last, n, m, &opts);
            let _ = services::send(&control_pub, reply);
            answered = true;
            next = state_sub.receive().ok().flatten().map(|s| *s);
        }
        if answered {
            let _ = control_notifier.notify();
        }
        waiting.answered(answered);
    }
    eprintln!("[controller] stopped");
    Ok(())
}

/// Per client id, the last sequence number answered and its reply.
type LastAnswers = Vec<(u64, u64, ControlMsg)>;

/// Carries out a policy swap; the status to publish. A refused swap keeps the
/// previous policy in place.
fn swap_policy(
    cmd: &ControllerCommand,
    status_seq: u64,
    active: &mut Active,
    factory: &PolicyFactory,
) -> ControllerStatus {
    let result = policy_from_code(cmd.policy)
        .ok_or_else(|| anyhow::anyhow!("unknown policy code {}", cmd.policy))
        .and_then(|k| factory(k, cmd.path().as_deref().map(Path::new), cmd.beta).map(|p| (k, p)));
    let mut st = ControllerStatus {
        seq: status_seq,
        stamp_ns: now_ns(),
        command_seq: cmd.seq,
        ok: 0,
        policy: policy_code(active.kind),
        message_len: 0,
        controller: 0,
        message: [0; 256],
    };
    let msg = match result {
        Ok((k, p)) => {
            *active = Active { kind: k, policy: p };
            st.ok = 1;
            st.policy = policy_code(k);
            format!("policy {k} active")
        }
        Err(e) => format!("refused: {e:#}"),
    };
    eprintln!("[controller] {msg}");
    let b = msg.as_bytes();
    let k = b.len().min(256);
    st.message[..k].copy_from_slice(&b[..k]);
    st.message_len = k as u32;
    st
}

fn answer(
    req: &StateMsg,
    active: &mut Active,
    running: &[u64],
    last: &mut LastAnswers,
    n: usize,
    m: usize,
    opts: &ControllerOptions,
) -> ControlMsg {
    let slot = last.iter().position(|(c, _, _)| *c == req.client);
    if let Some(k) = slot {
        let (_, seq, reply) = &last[k];
        if *seq == req.seq && req.episode == reply.episode {
            return *reply;
        }
    }
    let mut reply = ControlMsg::reply_to(req, active.kind, m);
    let (x, error) = match req.state(n, opts.state_limit) {
        Err(e) => (&req.x[..0], e),
        Ok(x) if req.episode != 0 && !running.contains(&req.episode) => {
            // Episode 0 is for ad-hoc queries (bench, tools); others must be the plant's.
            (x, ReplyError::UnknownEpisode)
        }
        Ok(x) if slot.is_some_and(|k| req.seq <= last[k].1) => (x, ReplyError::StaleSequence),
        Ok(x) => (x, ReplyError::None),
    };
    if error == ReplyError::None {
        let t0 = now_ns();
        let control = active.policy.control(x, &mut reply.u[..m]);
        // One clock read for the compute time and the reply's stamp.
        reply.stamp_ns = now_ns();
        reply.compute_ns = reply.stamp_ns - t0;
        reply.status = status_code(control.status);
        reply.intervened = control.intervened as u32;
        reply.filtered = control.filtered as u32;
        if let Some(e) = active.policy.expert_label() {
            reply.has_expert = 1;
            reply.expert_u[..m].copy_from_slice(&e[..m]);
        }
        if reply.u[..m].iter().any(|v| !v.is_finite()) {
            reply.error = ReplyError::PolicyFailed as u32;
        }
    } else {
        reply.error = error as u32;
        reply.stamp_ns = now_ns();
    }
    if reply.error == ReplyError::None as u32 {
        match slot {
            Some(k) => last[k] = (req.client, req.seq, reply),
            None => last.push((req.client, req.seq, reply)),
        }
    }
    reply
}
