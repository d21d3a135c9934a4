//! Every message that crosses a process boundary, in one place. Plain `#[repr(C)]`
//! structs of numbers and fixed arrays, so iceoryx2 can hand them over by shared
//! memory with no serialization. Every message carries a sequence number and a
//! timestamp (`CLOCK_MONOTONIC`, ns, comparable across processes on one machine).

use bytemuck::{Pod, Zeroable};
use cbfd_core::limits::*;
use cbfd_core::policy::PolicyKind;
use cbfd_core::qp::QpStatus;
use iceoryx2::prelude::ZeroCopySend;

/// Nanoseconds of `CLOCK_MONOTONIC`.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Plant (or any client) -> controller: "what is u at this state?"
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::StateMsg")]
pub struct StateMsg {
    /// Identifies the sender; echoed in the reply so each client keeps its own.
    pub client: u64,
    pub seq: u64,
    pub episode: u64,
    pub stamp_ns: u64,
    pub n: u32,
    pub _pad: u32,
    pub x: [f64; MAX_STATES],
}

impl StateMsg {
    pub fn new(client: u64, seq: u64, episode: u64, x: &[f64]) -> Self {
        let mut m = StateMsg {
            client,
            seq,
            episode,
            stamp_ns: now_ns(),
            n: x.len().min(MAX_STATES) as u32,
            _pad: 0,
            x: [0.0; MAX_STATES],
        };
        let n = m.n as usize;
        m.x[..n].copy_from_slice(&x[..n]);
        m
    }

    /// The state, if it is well-formed for a system of `n` states: the right
    /// dimension, finite, every entry within `limit` in magnitude. Sequence and
    /// episode are the controller's to check (they need its memory).
    pub fn state(&self, n: usize, limit: f64) -> Result<&[f64], ReplyError> {
        if self.n as usize != n || n > MAX_STATES {
            return Err(ReplyError::BadDimension);
        }
        let x = &self.x[..n];
        check_state(x, n, limit).map(|()| x)
    }
}

/// The check every transport runs on a state before a policy sees it: `n` entries,
/// each finite and at most `limit` in magnitude.
pub fn check_state(x: &[f64], n: usize, limit: f64) -> Result<(), ReplyError> {
    if x.len() != n {
        Err(ReplyError::BadDimension)
    } else if x.iter().any(|v| !v.is_finite()) {
        Err(ReplyError::NotFinite)
    } else if x.iter().any(|v| v.abs() > limit) {
        Err(ReplyError::OutOfRange)
    } else {
        Ok(())
    }
}

/// Why the controller refused a request (0 = it did not).
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReplyError {
    None = 0,
    /// Wrong dimension.
    BadDimension = 1,
    /// NaN or infinite entries.
    NotFinite = 2,
    /// Finite but outside the controller's accepted range.
    OutOfRange = 3,
    /// The episode is not the plant's current one.
    UnknownEpisode = 4,
    /// A sequence number at or below one already answered.
    StaleSequence = 5,
    /// The policy produced a non-finite control.
    PolicyFailed = 6,
}

impl ReplyError {
    pub fn from_code(c: u32) -> ReplyError {
        match c {
            0 => ReplyError::None,
            1 => ReplyError::BadDimension,
            2 => ReplyError::NotFinite,
            3 => ReplyError::OutOfRange,
            4 => ReplyError::UnknownEpisode,
            5 => ReplyError::StaleSequence,
            _ => ReplyError::PolicyFailed,
        }
    }
}

/// A [`PolicyKind`] on the wire (1..=6 and 8; 7 is [`FALLBACK_CODE`]); 0 and unknown
/// codes are none.
pub fn policy_code(kind: PolicyKind) -> u32 {
    match kind {
        PolicyKind::Qp => 1,
        PolicyKind::Exact => 2,
        PolicyKind::NominalQp => 3,
        PolicyKind::Nn => 4,
        PolicyKind::Shielded => 5,
        PolicyKind::Mix => 6,
        PolicyKind::Certified => 8,
    }
}

/// The policy of a wire code, if it names one.
pub fn policy_from_code(code: u32) -> Option<PolicyKind> {
    PolicyKind::ALL
        .into_iter()
        .find(|k| policy_code(*k) == code)
}

/// In telemetry: the plant's fallback acted (no well-formed reply in time).
pub const FALLBACK_CODE: u32 = 7;

/// What acted on a step, by its telemetry code: a policy's name or `fallback`.
pub fn actor_name(code: u32) -> &'static str {
    match policy_from_code(code) {
        Some(k) => k.as_str(),
        None if code == FALLBACK_CODE => "fallback",
        None => "unknown",
    }
}

pub fn status_code(s: QpStatus) -> u32 {
    match s {
        QpStatus::Solved => 0,
        QpStatus::Relaxed => 1,
        QpStatus::Infeasible => 2,
    }
}

pub fn status_from_code(c: u32) -> QpStatus {
    match c {
        0 => QpStatus::Solved,
        1 => QpStatus::Relaxed,
        _ => QpStatus::Infeasible,
    }
}

/// Controller -> client: the control for one `StateMsg`.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::ControlMsg")]
pub struct ControlMsg {
    pub client: u64,
    pub seq: u64,
    pub episode: u64,
    /// The request's stamp, echoed: the client's round trip is `now - state_stamp_ns`.
    pub state_stamp_ns: u64,
    pub stamp_ns: u64,
    pub compute_ns: u64,
    /// A [`ReplyError`] code; `u` is meaningless unless 0.
    pub error: u32,
    /// A [`PolicyCode`].
    pub policy: u32,
    /// The QP status code (0 solved, 1 relaxed, 2 infeasible).
    pub status: u32,
    pub intervened: u32,
    /// The safety filter changed the nominal control ([`cbfd_core::policy::Control::filtered`]).
    pub filtered: u32,
    pub _pad: u32,
    pub has_expert: u32,
    pub m: u32,
    pub u: [f64; MAX_INPUTS],
    /// The expert's control at the same state, when the policy computed it (mix).
    pub expert_u: [f64; MAX_INPUTS],
}

impl ControlMsg {
    /// An empty reply to `req` from `policy` for `m` inputs: the request's client,
    /// sequence, episode and stamp echoed, everything else zero.
    pub fn reply_to(req: &StateMsg, policy: PolicyKind, m: usize) -> ControlMsg {
        ControlMsg {
            client: req.client,
            seq: req.seq,
            episode: req.episode,
            state_stamp_ns: req.stamp_ns,
            policy: policy_code(policy),
            m: m as u32,
            ..Zeroable::zeroed()
        }
    }

    /// The control, if the reply is well-formed for `m` inputs: no error, the
    /// right dimension, finite. The plant applies nothing else.
    pub fn control(&self, m: usize) -> Option<&[f64]> {
        let ok = self.error == ReplyError::None as u32
            && self.m as usize == m
            && m <= MAX_INPUTS
            && self.u[..m].iter().all(|v| v.is_finite());
        ok.then(|| &self.u[..m])
    }

    /// The expert's label, if the reply carries a finite one for `m` inputs.
    pub fn label(&self, m: usize) -> Option<[f64; MAX_INPUTS]> {
        (self.has_expert != 0
            && m <= MAX_INPUTS
            && self.expert_u[..m].iter().all(|v| v.is_finite()))
        .then_some(self.expert_u)
    }
}

/// Why a step's flags are set.
pub mod flags {
    pub const DEADLINE_MISS: u32 = 1;
    pub const RELAXED: u32 = 2;
    pub const INFEASIBLE: u32 = 4;
    pub const INTERVENED: u32 = 8;
    pub const REFUSED: u32 = 16;
    pub const FILTERED: u32 = 32;
}

/// How an episode ended, on the wire (0 = still running).
pub fn end_code(e: Option<cbfd_core::simulate::EpisodeEnd>) -> u32 {
    use cbfd_core::simulate::EpisodeEnd::*;
    match e {
        None => 0,
        Some(Goal) => 1,
        Some(Collision) => 2,
        Some(Horizon) => 3,
    }
}

pub fn end_from_code(c: u32) -> Option<cbfd_core::simulate::EpisodeEnd> {
    use cbfd_core::simulate::EpisodeEnd::*;
    match c {
        1 => Some(Goal),
        2 => Some(Collision),
        3 => Some(Horizon),
        _ => None,
    }
}

/// Plant -> anyone: one step as it happened. Never waited on by the plant.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::TelemetryMsg")]
pub struct TelemetryMsg {
    pub seq: u64,
    pub episode: u64,
    pub step: u64,
    pub stamp_ns: u64,
    pub compute_ns: u64,
    pub round_trip_ns: u64,
    pub lateness_ns: i64,
    pub t: f64,
    pub h_min: f64,
    pub n: u32,
    pub m: u32,
    pub l: u32,
    pub nb: u32,
    pub policy: u32,
    pub flags: u32,
    pub has_expert: u32,
    /// [`end_code`] after this step.
    pub end: u32,
    /// The state before the step.
    pub x: [f64; MAX_STATES],
    pub u: [f64; MAX_INPUTS],
    pub expert_u: [f64; MAX_INPUTS],
    pub w: [f64; MAX_DISTURBANCES],
    pub h: [f64; MAX_BARRIERS],
}

/// What a plant command asks.
pub mod plant_command {
    /// Start episode `episode` from `x0` (or a sampled state when `has_x0 == 0`).
    pub const RESET: u32 = 1;
    /// Stop the plant process.
    pub const SHUTDOWN: u32 = 2;
}

/// Disturbance selection on the wire.
pub mod disturbance_code {
    pub const NONE: u32 = 0;
    pub const CONSTANT: u32 = 1;
    pub const RANDOM: u32 = 2;
    pub const WORST: u32 = 3;
    /// The plant's command-line default.
    pub const DEFAULT: u32 = 99;
}

/// Client -> plant.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::PlantCommand")]
pub struct PlantCommand {
    pub seq: u64,
    pub stamp_ns: u64,
    pub kind: u32,
    pub has_x0: u32,
    pub episode: u64,
    pub seed: u64,
    /// Episode length in steps (0: the plant's own).
    pub horizon: u64,
    pub disturbance: u32,
    /// 1: every step waits for its control (resent until answered), no fallback
    /// and no deadline: the episode is the same function of its seed as in
    /// process, however loaded the machine. For DAgger's rollouts.
    pub strict: u32,
    pub constant_w: [f64; MAX_DISTURBANCES],
    pub x0: [f64; MAX_STATES],
}

impl PlantCommand {
    /// The initial state and disturbance of a `RESET`, checked against the
    /// scenario: a finite `x0` of its dimension, a known disturbance code, a
    /// constant inside `W`. `default` is the plant's own disturbance.
    pub fn reset(
        &self,
        sc: &cbfd_core::Model,
        default: &cbfd_core::disturbance::DisturbanceSpec,
    ) -> Result<(Vec<f64>, cbfd_core::disturbance::Disturbance), String> {
        use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
        let (n, l) = (sc.system.n(), sc.system.l());
        let x0 = if self.has_x0 != 0 {
            self.x0[..n].to_vec()
        } else {
            sc.sample_initial_states(1, self.seed).remove(0)
        };
        sc.check_state("reset x0", &x0).map_err(|e| e.to_string())?;
        let spec = match self.disturbance {
            disturbance_code::NONE => DisturbanceSpec::None,
            disturbance_code::RANDOM => DisturbanceSpec::Random,
            disturbance_code::WORST => DisturbanceSpec::Worst,
            disturbance_code::CONSTANT => DisturbanceSpec::Constant(self.constant_w[..l].to_vec()),
            disturbance_code::DEFAULT => default.clone(),
            c => return Err(format!("unknown disturbance code {c}")),
        };
        let d = Disturbance::new(&spec, &sc.system, self.seed).map_err(|e| e.to_string())?;
        Ok((x0, d))
    }
}

/// Plant -> anyone: an episode started (so the controller knows it) or ended.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::EpisodeMsg")]
pub struct EpisodeMsg {
    pub seq: u64,
    pub stamp_ns: u64,
    pub episode: u64,
    /// 0 = started, else [`end_code`].
    pub end: u32,
    pub _pad: u32,
    pub steps: u64,
    pub deadline_misses: u64,
    pub relaxed_steps: u64,
    pub infeasible_steps: u64,
    pub refused_steps: u64,
    pub time: f64,
    pub min_h: f64,
}

/// What a controller command asks.
pub mod controller_command {
    /// Switch policy (and, for nn/shielded/mix, load weights from `path`).
    pub const SET_POLICY: u32 = 1;
    pub const SHUTDOWN: u32 = 2;
}

/// Longest weights path on the wire.
pub const MAX_PATH: usize = 512;

/// Client -> controller: change the policy or weights while running.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::ControllerCommand")]
pub struct ControllerCommand {
    pub seq: u64,
    pub stamp_ns: u64,
    pub kind: u32,
    pub policy: u32,
    /// DAgger's beta for `mix`.
    pub beta: f64,
    pub path_len: u32,
    pub _pad: u32,
    pub path: [u8; MAX_PATH],
}

impl ControllerCommand {
    pub fn set_policy(seq: u64, policy: PolicyKind, beta: f64, path: Option<&str>) -> Self {
        let mut c = ControllerCommand {
            seq,
            stamp_ns: now_ns(),
            kind: controller_command::SET_POLICY,
            policy: policy_code(policy),
            beta,
            path_len: 0,
            _pad: 0,
            path: [0; MAX_PATH],
        };
        if let Some(p) = path {
            let b = p.as_bytes();
            let k = b.len().min(MAX_PATH);
            c.path[..k].copy_from_slice(&b[..k]);
            c.path_len = k as u32;
        }
        c
    }
    pub fn path(&self) -> Option<String> {
        let k = (self.path_len as usize).min(MAX_PATH);
        (k > 0).then(|| String::from_utf8_lossy(&self.path[..k]).into_owned())
    }
}

/// Controller -> anyone: the outcome of a command (so a client knows a swap took).
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::ControllerStatus")]
pub struct ControllerStatus {
    pub seq: u64,
    pub stamp_ns: u64,
    /// The command's seq this answers.
    pub command_seq: u64,
    pub ok: u32,
    pub policy: u32,
    pub message_len: u32,
    /// Which controller of `up --controllers M` answers.
    pub controller: u32,
    pub message: [u8; 256],
}

/// DAgger client -> anyone (the recorder): one trained and validated network.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend, Pod, Zeroable)]
#[type_name("cbfd::DaggerProgress")]
pub struct DaggerProgress {
    pub seq: u64,
    pub stamp_ns: u64,
    pub network: u64,
    pub dataset_size: u64,
    pub collisions: u64,
    pub beta: f64,
    pub train_loss: f64,
    pub val_loss: f64,
    pub reach_rate: f64,
    pub imitation_rmse: f64,
}

#[cfg(test)]
mod tests {
    //! The fuzz target `fuzz/fuzz_targets/wire.rs` in miniature, so every `cargo
    //! test` also throws random and half-valid bytes at the checks.
    use super::*;
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};

    /// A message from the first bytes of `data`: any bytes make a value (`Pod`).
    fn read<T: Pod>(data: &[u8]) -> T {
        bytemuck::pod_read_unaligned(&data[..std::mem::size_of::<T>()])
    }

    /// Mostly-valid messages with a few fields or bytes garbled.
    fn garbled<T: Pod>(valid: T, rng: &mut Xoshiro256PlusPlus) -> T {
        let size = std::mem::size_of::<T>();
        let mut bytes = bytemuck::bytes_of(&valid).to_vec();
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..size);
            bytes[i] = match rng.random_range(0..3) {
                0 => rng.random(),
                1 => 0xff,
                _ => 0x7f,
            };
        }
        read(&bytes)
    }

    #[test]
    fn random_bytes_never_pass_as_bad_values() {
        let sc = cbfd_core::Scenario::from_toml(include_str!("../../config/water_vehicle.toml"))
            .unwrap()
            .model;
        let (n, m) = (sc.system.n(), sc.system.m());
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let state = StateMsg::new(1, 2, 0, &[8.5, 8.0, 0.3]);
        let mut control: ControlMsg = read(&[0u8; 512]);
        control.m = 1;
        control.u[0] = 0.5;
        let mut reset: PlantCommand = read(&[0u8; 512]);
        reset.kind = plant_command::RESET;
        reset.has_x0 = 1;
        reset.x0[..3].copy_from_slice(&[8.5, 8.0, 0.3]);
        let (mut states_ok, mut controls_ok, mut resets_ok) = (0, 0, 0);
        for k in 0..20_000 {
            let noise: Vec<u8> = (0..512).map(|_| rng.random()).collect();
            let (s, c, p) = if k % 2 == 0 {
                (
                    read::<StateMsg>(&noise),
                    read::<ControlMsg>(&noise),
                    read::<PlantCommand>(&noise),
                )
            } else {
                (
                    garbled(state, &mut rng),
                    garbled(control, &mut rng),
                    garbled(reset, &mut rng),
                )
            };
            if let Ok(x) = s.state(n, 1e6) {
                assert!(x.len() == n && x.iter().all(|v| v.is_finite() && v.abs() <= 1e6));
                states_ok += 1;
            }
            if let Some(u) = c.control(m) {
                assert!(u.len() == m && u.iter().all(|v| v.is_finite()));
                controls_ok += 1;
            }
            if let Some(l) = c.label(m) {
                assert!(l[..m].iter().all(|v| v.is_finite()));
            }
            if let Ok((x0, _)) = p.reset(&sc, &cbfd_core::disturbance::DisturbanceSpec::Random) {
                assert!(x0.len() == n && x0.iter().all(|v| v.is_finite()));
                resets_ok += 1;
            }
        }
        // The garbled half keeps some messages valid: the checks are not refusing all.
        assert!(states_ok > 100 && controls_ok > 100 && resets_ok > 100);
    }
}
