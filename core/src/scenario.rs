//! Scenario files (TOML): the system, its barriers, `W`, `U`, `X0`, the goal, the
//! reference controller and the run parameters. Every error names its key.

use crate::barrier::{Barrier, Shape};
use crate::error::{Error, Result};
use crate::limits::*;
use crate::reference::Reference;
use crate::system::{BoxSet, Dynamics, System};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::Deserialize;

/// The goal region `sum_j (x[states[j]] - center[j])^2 < radius_sq`.
#[derive(Clone, Debug, PartialEq)]
pub struct Goal {
    pub states: Vec<usize>,
    pub center: Vec<f64>,
    pub radius_sq: f64,
}

impl Goal {
    pub fn contains(&self, x: &[f64]) -> bool {
        let d2: f64 = self
            .states
            .iter()
            .zip(&self.center)
            .map(|(s, c)| (x[*s] - c).powi(2))
            .sum();
        d2 < self.radius_sq
    }
}

/// The parameters of Algorithm 1 (the paper's values where it gives them).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaggerConfig {
    /// `N`, the number of DAgger iterations.
    pub iterations: usize,
    /// `p` of `beta = p^i`.
    pub p: f64,
    /// `|X0^s|`, the sampled initial states.
    pub initial_states: usize,
    /// Held-out initial states for validation.
    pub validation_states: usize,
    /// Rollout horizon in seconds (defaults to the scenario's).
    pub horizon_s: Option<f64>,
    /// Keep one visited state in this many (1 = all).
    pub subsample: usize,
    /// The disturbance of the training rollouts (the paper trains on w = 0).
    pub disturbance: String,
    /// Added to every circle's `radius_sq` for the teacher only: the NN imitates a
    /// slightly more cautious expert, so that its imitation error is not a collision.
    pub label_margin: f64,
    /// Episodes the falsifier may run against each new network (0: off, the paper's
    /// algorithm). Its worst cases are labelled by the expert and added to `D`, and
    /// their initial states to `X0^s` (the paper's conclusion proposes this).
    pub falsify_budget: usize,
    /// How many worst cases each falsifier run contributes.
    pub counterexamples: usize,
    pub seed: u64,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        DaggerConfig {
            iterations: 12,
            p: 0.5,
            initial_states: 40,
            validation_states: 50,
            horizon_s: None,
            subsample: 2,
            disturbance: "none".into(),
            label_margin: 0.0,
            falsify_budget: 0,
            counterexamples: 8,
            seed: 11,
        }
    }
}

/// The network and its training (used by `cbfd dagger`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NnConfig {
    pub hidden: Vec<usize>,
    /// `relu` or `tanh`.
    pub activation: String,
    /// `huber` (robust to the expert's rare huge controls) or `mse`.
    pub loss: String,
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    /// Epochs without validation improvement before training stops.
    pub patience: usize,
    /// Samples drawn per epoch (at most the training set): bounds the cost of an
    /// epoch as DAgger's dataset grows.
    pub samples_per_epoch: usize,
    pub seed: u64,
}

impl Default for NnConfig {
    fn default() -> Self {
        NnConfig {
            hidden: vec![32, 32],
            activation: "relu".into(),
            loss: "huber".into(),
            epochs: 60,
            batch_size: 256,
            learning_rate: 3e-3,
            weight_decay: 1e-4,
            patience: 8,
            samples_per_epoch: 32768,
            seed: 3,
        }
    }
}

/// A validated scenario.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub name: String,
    pub system: System,
    pub barriers: Vec<Barrier>,
    pub reference: Reference,
    pub goal: Option<Goal>,
    pub initial: BoxSet,
    pub dt: f64,
    /// Episode length in steps.
    pub horizon: usize,
    pub seed: u64,
    pub dagger: DaggerConfig,
    pub nn: NnConfig,
    /// A hash of everything that changes what a policy should do here.
    pub hash: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    dt: f64,
    horizon_s: f64,
    #[serde(default)]
    seed: u64,
    system: RawSystem,
    disturbance: RawDisturbance,
    input: Option<RawBox>,
    reference: RawReference,
    goal: Option<RawGoal>,
    initial: RawBox,
    #[serde(rename = "barrier")]
    barriers: Vec<RawBarrier>,
    #[serde(default)]
    dagger: DaggerConfig,
    #[serde(default)]
    nn: NnConfig,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSystem {
    kind: String,
    speed: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDisturbance {
    matrix: Vec<Vec<f64>>,
    lower: Vec<f64>,
    upper: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBox {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawReference {
    kind: String,
    gain: Option<f64>,
    position: Option<Vec<usize>>,
    heading: Option<usize>,
    velocity: Option<usize>,
    target: Option<Vec<f64>>,
    kp: Option<f64>,
    kd: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGoal {
    states: Vec<usize>,
    center: Vec<f64>,
    radius_sq: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBarrier {
    name: Option<String>,
    kind: String,
    states: Option<Vec<usize>>,
    center: Option<Vec<f64>>,
    radius_sq: Option<f64>,
    normal: Option<Vec<f64>>,
    offset: Option<f64>,
    relative_degree: usize,
    class_k: Vec<f64>,
}

fn finite(key: &str, v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::invalid(key, format!("must be finite, got {v}")))
    }
}

fn finite_all(key: &str, v: &[f64]) -> Result<()> {
    for (i, x) in v.iter().enumerate() {
        finite(&format!("{key}[{i}]"), *x)?;
    }
    Ok(())
}

fn positive(key: &str, v: f64) -> Result<f64> {
    finite(key, v)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(Error::invalid(key, format!("must be > 0, got {v}")))
    }
}

fn parse_box(key: &str, b: &RawBox, dim: usize, what: &str) -> Result<BoxSet> {
    if b.lower.len() != dim || b.upper.len() != dim {
        return Err(Error::invalid(
            key,
            format!(
                "lower and upper must have {dim} entries ({what}), got {} and {}",
                b.lower.len(),
                b.upper.len()
            ),
        ));
    }
    finite_all(&format!("{key}.lower"), &b.lower)?;
    finite_all(&format!("{key}.upper"), &b.upper)?;
    for i in 0..dim {
        if b.lower[i] > b.upper[i] {
            return Err(Error::invalid(
                format!("{key}.lower[{i}]"),
                format!("lower {} > upper {}", b.lower[i], b.upper[i]),
            ));
        }
    }
    Ok(BoxSet::new(&b.lower, &b.upper))
}

fn check_states(key: &str, states: &[usize], n: usize) -> Result<()> {
    if states.is_empty() {
        return Err(Error::invalid(key, "must name at least one state"));
    }
    for (i, s) in states.iter().enumerate() {
        if *s >= n {
            return Err(Error::invalid(
                format!("{key}[{i}]"),
                format!("state index {s} out of range (the system has {n} states)"),
            ));
        }
    }
    Ok(())
}

/// FNV-1a, for a stable scenario fingerprint.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::argument("--config", format!("{}: {e}", path.display())))?;
        Self::from_toml(&text)
    }

    /// Parses and validates scenario TOML.
    pub fn from_toml(text: &str) -> Result<Self> {
        let raw: RawScenario = toml::from_str(text).map_err(|e| Error::Parse(e.to_string()))?;
        Self::from_raw(raw)
    }

    fn from_raw(raw: RawScenario) -> Result<Self> {
        let dt = positive("dt", raw.dt)?;
        let horizon_s = positive("horizon_s", raw.horizon_s)?;
        let dynamics = match raw.system.kind.as_str() {
            "unicycle" => Dynamics::Unicycle {
                speed: finite(
                    "system.speed",
                    raw.system
                        .speed
                        .ok_or_else(|| Error::invalid("system.speed", "required for unicycle"))?,
                )?,
            },
            "double_integrator" => {
                if raw.system.speed.is_some() {
                    return Err(Error::invalid(
                        "system.speed",
                        "not a parameter of double_integrator",
                    ));
                }
                Dynamics::DoubleIntegrator
            }
            k => {
                return Err(Error::invalid(
                    "system.kind",
                    format!("unknown system `{k}` (unicycle, double_integrator)"),
                ))
            }
        };
        let (n, m) = (dynamics.state_dim(), dynamics.input_dim());

        let d = &raw.disturbance;
        let l = d.lower.len();
        if l > MAX_DISTURBANCES {
            return Err(Error::invalid(
                "disturbance.lower",
                format!("at most {MAX_DISTURBANCES} disturbance channels"),
            ));
        }
        let w_box = parse_box(
            "disturbance",
            &RawBox {
                lower: d.lower.clone(),
                upper: d.upper.clone(),
            },
            l,
            "one per disturbance channel",
        )?;
        if d.matrix.len() != n {
            return Err(Error::invalid(
                "disturbance.matrix",
                format!("must have {n} rows (one per state), got {}", d.matrix.len()),
            ));
        }
        let mut disturbance_matrix = [[0.0; MAX_DISTURBANCES]; MAX_STATES];
        for (i, row) in d.matrix.iter().enumerate() {
            let key = format!("disturbance.matrix[{i}]");
            if row.len() != l {
                return Err(Error::invalid(
                    key,
                    format!("must have {l} entries (one per channel), got {}", row.len()),
                ));
            }
            finite_all(&key, row)?;
            disturbance_matrix[i][..l].copy_from_slice(row);
        }
        let u_box = match &raw.input {
            Some(b) => Some(parse_box("input", b, m, "one per input")?),
            None => None,
        };
        let system = System {
            dynamics,
            disturbance_matrix,
            w_box,
            u_box,
        };

        let goal = match &raw.goal {
            Some(g) => {
                check_states("goal.states", &g.states, n)?;
                if g.center.len() != g.states.len() {
                    return Err(Error::invalid(
                        "goal.center",
                        format!("must have {} entries, like goal.states", g.states.len()),
                    ));
                }
                finite_all("goal.center", &g.center)?;
                positive("goal.radius_sq", g.radius_sq)?;
                Some(Goal {
                    states: g.states.clone(),
                    center: g.center.clone(),
                    radius_sq: g.radius_sq,
                })
            }
            None => None,
        };

        let r = &raw.reference;
        let reference = match r.kind.as_str() {
            "heading" => {
                let position = r.position.clone().unwrap_or(vec![0, 1]);
                if position.len() != 2 {
                    return Err(Error::invalid("reference.position", "needs two states"));
                }
                check_states("reference.position", &position, n)?;
                let heading = r.heading.unwrap_or(2);
                check_states("reference.heading", &[heading], n)?;
                let target = match (&r.target, &goal) {
                    (Some(t), _) => t.clone(),
                    (None, Some(g)) if g.center.len() == 2 => g.center.clone(),
                    _ => {
                        return Err(Error::invalid(
                            "reference.target",
                            "required (no 2-D goal to aim at)",
                        ))
                    }
                };
                if target.len() != 2 {
                    return Err(Error::invalid("reference.target", "needs two entries"));
                }
                finite_all("reference.target", &target)?;
                Reference::Heading {
                    gain: positive("reference.gain", r.gain.unwrap_or(1.0))?,
                    position: [position[0], position[1]],
                    heading,
                    target: [target[0], target[1]],
                }
            }
            "pd" => {
                let position = r.position.clone().unwrap_or(vec![0]);
                let velocity = r.velocity.unwrap_or(1);
                check_states("reference.position", &position, n)?;
                check_states("reference.velocity", &[velocity], n)?;
                let target = r.target.clone().unwrap_or(vec![0.0]);
                if target.len() != 1 {
                    return Err(Error::invalid("reference.target", "needs one entry"));
                }
                Reference::Pd {
                    kp: positive("reference.kp", r.kp.unwrap_or(1.0))?,
                    kd: positive("reference.kd", r.kd.unwrap_or(1.0))?,
                    position: position[0],
                    velocity,
                    target: finite("reference.target[0]", target[0])?,
                }
            }
            k => {
                return Err(Error::invalid(
                    "reference.kind",
                    format!("unknown reference `{k}` (heading, pd)"),
                ))
            }
        };

        let initial = parse_box("initial", &raw.initial, n, "one per state")?;

        if raw.barriers.is_empty() {
            return Err(Error::invalid(
                "barrier",
                "at least one [[barrier]] is required",
            ));
        }
        if raw.barriers.len() > MAX_BARRIERS {
            return Err(Error::invalid(
                "barrier",
                format!("at most {MAX_BARRIERS} barriers"),
            ));
        }
        let mut barriers = Vec::new();
        for (i, b) in raw.barriers.iter().enumerate() {
            let key = |k: &str| format!("barrier[{i}].{k}");
            let name = b.name.clone().unwrap_or(format!("barrier_{}", i + 1));
            let shape = match b.kind.as_str() {
                "circle" => {
                    let states = b
                        .states
                        .clone()
                        .ok_or_else(|| Error::invalid(key("states"), "required for circle"))?;
                    check_states(&key("states"), &states, n)?;
                    let center = b
                        .center
                        .clone()
                        .ok_or_else(|| Error::invalid(key("center"), "required for circle"))?;
                    if center.len() != states.len() {
                        return Err(Error::invalid(
                            key("center"),
                            format!("must have {} entries, like states", states.len()),
                        ));
                    }
                    finite_all(&key("center"), &center)?;
                    let radius_sq = finite(
                        &key("radius_sq"),
                        b.radius_sq
                            .ok_or_else(|| Error::invalid(key("radius_sq"), "required"))?,
                    )?;
                    if radius_sq < 0.0 {
                        return Err(Error::invalid(
                            key("radius_sq"),
                            format!("the squared radius must be >= 0, got {radius_sq}"),
                        ));
                    }
                    Shape::Circle {
                        states,
                        center,
                        radius_sq,
                    }
                }
                "halfspace" => {
                    let normal = b
                        .normal
                        .clone()
                        .ok_or_else(|| Error::invalid(key("normal"), "required for halfspace"))?;
                    if normal.len() != n {
                        return Err(Error::invalid(
                            key("normal"),
                            format!("must have {n} entries"),
                        ));
                    }
                    finite_all(&key("normal"), &normal)?;
                    Shape::HalfSpace {
                        normal,
                        offset: finite(&key("offset"), b.offset.unwrap_or(0.0))?,
                    }
                }
                k => {
                    return Err(Error::invalid(
                        key("kind"),
                        format!("unknown barrier kind `{k}` (circle, halfspace)"),
                    ))
                }
            };
            if !(1..=2).contains(&b.relative_degree) {
                return Err(Error::invalid(
                    key("relative_degree"),
                    format!("must be 1 or 2, got {}", b.relative_degree),
                ));
            }
            if b.class_k.len() != b.relative_degree {
                return Err(Error::invalid(
                    key("class_k"),
                    format!(
                        "needs one gain per order ({}), got {}",
                        b.relative_degree,
                        b.class_k.len()
                    ),
                ));
            }
            let mut gains = [0.0; 2];
            for (j, k) in b.class_k.iter().enumerate() {
                gains[j] = positive(&format!("barrier[{i}].class_k[{j}]"), *k)?;
            }
            barriers.push(Barrier {
                name,
                shape,
                relative_degree: b.relative_degree,
                gains,
            });
        }

        // Geometry: X0 must be safe, and the goal reachable.
        for b in &barriers {
            let lowest = min_h_over_box(b, &initial);
            if lowest < 0.0 {
                return Err(Error::invalid(
                    "initial",
                    format!(
                        "X0 overlaps the unsafe set of barrier `{}` (min h over X0 = {lowest:.4})",
                        b.name
                    ),
                ));
            }
            if let Some(g) = &goal {
                let mut x = [0.0; MAX_STATES];
                for i in 0..n {
                    x[i] = 0.5 * (initial.lower[i] + initial.upper[i]);
                }
                for (s, c) in g.states.iter().zip(&g.center) {
                    x[*s] = *c;
                }
                let depends_on_goal_states_only = match &b.shape {
                    Shape::Circle { states, .. } => states.iter().all(|s| g.states.contains(s)),
                    Shape::HalfSpace { normal, .. } => normal
                        .iter()
                        .enumerate()
                        .all(|(i, a)| *a == 0.0 || g.states.contains(&i)),
                };
                if depends_on_goal_states_only && b.h(&x[..n]) < 0.0 {
                    return Err(Error::invalid(
                        "goal.center",
                        format!(
                            "the goal lies inside the unsafe set of barrier `{}`",
                            b.name
                        ),
                    ));
                }
            }
        }

        let dagger = raw.dagger;
        if dagger.iterations == 0 {
            return Err(Error::invalid("dagger.iterations", "must be >= 1"));
        }
        if !(dagger.p > 0.0 && dagger.p < 1.0) {
            return Err(Error::invalid("dagger.p", "must lie in (0, 1)"));
        }
        if dagger.initial_states == 0 {
            return Err(Error::invalid("dagger.initial_states", "must be >= 1"));
        }
        if dagger.validation_states == 0 {
            return Err(Error::invalid("dagger.validation_states", "must be >= 1"));
        }
        if dagger.falsify_budget == 1 {
            return Err(Error::invalid(
                "dagger.falsify_budget",
                "must be 0 (off) or >= 2",
            ));
        }
        if dagger.counterexamples == 0 {
            return Err(Error::invalid("dagger.counterexamples", "must be >= 1"));
        }
        if dagger.subsample == 0 {
            return Err(Error::invalid("dagger.subsample", "must be >= 1"));
        }
        if let Err(e) = dagger
            .disturbance
            .parse::<crate::disturbance::DisturbanceSpec>()
        {
            return Err(Error::invalid("dagger.disturbance", e.to_string()));
        }
        if !(dagger.label_margin.is_finite() && dagger.label_margin >= 0.0) {
            return Err(Error::invalid(
                "dagger.label_margin",
                "must be finite and >= 0",
            ));
        }
        if let Some(h) = dagger.horizon_s {
            positive("dagger.horizon_s", h)?;
        }
        let nn = raw.nn;
        if nn.hidden.is_empty() || nn.hidden.contains(&0) {
            return Err(Error::invalid(
                "nn.hidden",
                "needs at least one non-empty layer",
            ));
        }
        if !["relu", "tanh"].contains(&nn.activation.as_str()) {
            return Err(Error::invalid(
                "nn.activation",
                format!("unknown activation `{}` (relu, tanh)", nn.activation),
            ));
        }
        if !["huber", "mse"].contains(&nn.loss.as_str()) {
            return Err(Error::invalid(
                "nn.loss",
                format!("unknown loss `{}` (huber, mse)", nn.loss),
            ));
        }
        positive("nn.learning_rate", nn.learning_rate)?;
        if !(nn.weight_decay.is_finite() && nn.weight_decay >= 0.0) {
            return Err(Error::invalid("nn.weight_decay", "must be finite and >= 0"));
        }
        for (key, v) in [
            ("nn.batch_size", nn.batch_size),
            ("nn.epochs", nn.epochs),
            ("nn.samples_per_epoch", nn.samples_per_epoch),
        ] {
            if v == 0 {
                return Err(Error::invalid(key, "must be >= 1"));
            }
        }

        let horizon = (horizon_s / dt).round().max(1.0) as usize;
        let mut sc = Scenario {
            name: raw.name,
            system,
            barriers,
            reference,
            goal,
            initial,
            dt,
            horizon,
            seed: raw.seed,
            dagger,
            nn,
            hash: 0,
        };
        sc.hash = fnv1a(
            format!(
                "{:?}{:?}{:?}{:?}{:?}{}",
                sc.system, sc.barriers, sc.reference, sc.goal, sc.initial, sc.dt
            )
            .as_bytes(),
        );
        // Relative degree and u-w coupling, at states spread over the region of interest.
        let samples = sc.check_samples();
        for b in &sc.barriers {
            b.check(&sc.system, &samples)?;
        }
        Ok(sc)
    }

    fn check_samples(&self) -> Vec<Vec<f64>> {
        let n = self.system.n();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x5eed);
        let mut lo = self.initial.lower;
        let mut hi = self.initial.upper;
        for b in &self.barriers {
            if let Shape::Circle { states, center, .. } = &b.shape {
                for (s, c) in states.iter().zip(center) {
                    lo[*s] = lo[*s].min(*c - 1.0);
                    hi[*s] = hi[*s].max(*c + 1.0);
                }
            }
        }
        (0..64)
            .map(|_| {
                (0..n)
                    .map(|i| {
                        if lo[i] < hi[i] {
                            rng.random_range(lo[i]..hi[i])
                        } else {
                            lo[i]
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// `count` initial states drawn uniformly from `X0` with `seed`.
    pub fn sample_initial_states(&self, count: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..count)
            .map(|_| self.sample_initial_state(&mut rng))
            .collect()
    }

    /// One state drawn uniformly from `X0` (a pinned coordinate keeps its value).
    pub fn sample_initial_state(&self, rng: &mut Xoshiro256PlusPlus) -> Vec<f64> {
        (0..self.system.n())
            .map(|i| {
                let (lo, hi) = (self.initial.lower[i], self.initial.upper[i]);
                if lo < hi {
                    rng.random_range(lo..hi)
                } else {
                    lo
                }
            })
            .collect()
    }

    /// `min_i h_i(x)` and the index of that barrier.
    pub fn min_h(&self, x: &[f64]) -> (f64, usize) {
        let mut best = (f64::INFINITY, 0);
        for (i, b) in self.barriers.iter().enumerate() {
            let h = b.h(x);
            if h < best.0 {
                best = (h, i);
            }
        }
        best
    }

    /// The `w` in `W` that minimizes the most active (smallest-`h`) barrier's `psi_m`.
    pub fn worst_disturbance(&self, x: &[f64]) -> [f64; MAX_DISTURBANCES] {
        let (_, i) = self.min_h(x);
        let at = self.system.at(x);
        self.barriers[i]
            .row(&self.system, &at, x)
            .worst_case(&self.system.w_box)
            .0
    }

    /// The smallest [`crate::barrier::RobustRow::safe_set_margin`] over the barriers: `>= 0` iff the
    /// robust HOCBF guarantees safety from `x` (the paper asks `X0` to lie in this set).
    pub fn safe_set_margin(&self, x: &[f64]) -> f64 {
        let at = self.system.at(x);
        self.barriers
            .iter()
            .map(|b| {
                b.row(&self.system, &at, x)
                    .safe_set_margin(&self.system.w_box)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The teacher's scenario for DAgger: every circle grown by `dagger.label_margin`.
    pub fn with_label_margin(&self) -> Scenario {
        let mut sc = self.clone();
        let m = self.dagger.label_margin;
        if m > 0.0 {
            for b in &mut sc.barriers {
                if let Shape::Circle { radius_sq, .. } = &mut b.shape {
                    *radius_sq += m;
                }
            }
        }
        sc
    }

    /// This scenario with `X0` pinned to one state (to replay a case). The hash is
    /// kept: a policy trained for the scenario applies unchanged.
    pub fn with_initial_state(&self, x0: &[f64]) -> Result<Scenario> {
        self.check_state("--x0", x0)?;
        let mut sc = self.clone();
        sc.initial.lower[..x0.len()].copy_from_slice(x0);
        sc.initial.upper[..x0.len()].copy_from_slice(x0);
        Ok(sc)
    }

    /// Checks a state given by a user or a peer: length and finiteness.
    pub fn check_state(&self, arg: &str, x: &[f64]) -> Result<()> {
        let n = self.system.n();
        if x.len() != n {
            return Err(Error::argument(
                arg,
                format!("expected {n} values (the state dimension), got {}", x.len()),
            ));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(Error::argument(
                arg,
                format!("entry {i} is not finite ({})", x[i]),
            ));
        }
        Ok(())
    }
}

/// `min h` over a box (exact for circles and half-spaces).
fn min_h_over_box(b: &Barrier, bx: &BoxSet) -> f64 {
    match &b.shape {
        Shape::Circle {
            states,
            center,
            radius_sq,
        } => {
            let d2: f64 = states
                .iter()
                .zip(center)
                .map(|(s, c)| {
                    let nearest = c.clamp(bx.lower[*s], bx.upper[*s]);
                    (nearest - c).powi(2)
                })
                .sum();
            d2 - radius_sq
        }
        Shape::HalfSpace { normal, offset } => {
            normal
                .iter()
                .enumerate()
                .map(|(i, a)| (a * bx.lower[i]).min(a * bx.upper[i]))
                .sum::<f64>()
                - offset
        }
    }
}
