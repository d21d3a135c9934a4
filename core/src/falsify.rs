//! The falsifier: a search over initial states in `X0` and Lipschitz disturbance
//! signals in `W` for the run of a policy that comes closest to an obstacle (or
//! into one), and for the steps whose control violates a robust row (eq. HOCBD2).
//!
//! The paper leaves verification of the NN to future work; this is the empirical
//! part of it. Random search spreads candidates over the space, then each of the
//! best few is refined by a (1 + lambda) evolution strategy with a step size that
//! grows on success and shrinks on failure. Every candidate is a pair
//! `(x0, knots)`, and a finding replays exactly: `cbfd simulate --x0 .. --disturbance
//! knots:..` steps the same trajectory.

use crate::disturbance::{Disturbance, DisturbanceSpec};
use crate::error::{Error, Result};
use crate::limits::*;
use crate::model::Model;
use crate::policy::Policy;
use crate::shard::{piece, Shard};
use crate::simulate::{run_episode, EpisodeEnd};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// A row counts as violated beyond this (the exact QP meets its rows to rounding).
const ROW_TOLERANCE: f64 = 1e-7;

/// How hard to search; see [`FalsifySettings::builder`].
#[derive(Clone, Debug)]
pub struct FalsifySettings {
    /// Episodes to run in all.
    pub budget: usize,
    /// Seconds between the knots of the disturbance signal.
    pub knot_period: f64,
    /// Bound on `|dw/dt|` per channel; `None`: the scenario's `disturbance.rate_bound`
    /// where it sets one, else twice the width of `W` per second.
    pub lipschitz: Option<f64>,
    /// How many of the random candidates are refined (and reported).
    pub elites: usize,
    /// The share of the budget spent on random search.
    pub random_share: f64,
    /// Search all of `X0`, not only its part inside `C_1 n .. n C_m` (where the
    /// paper's guarantee applies; the shipped `X0` is not inside it).
    pub anywhere: bool,
    /// Children of each elite per generation of the refinement. Fixed, not taken
    /// from the core count: the search is the same on every machine.
    pub children_per_elite: usize,
    /// Independent searches the budget is split into (an island model): each has
    /// its share of the budget, its own seed and its own elites; the report keeps the
    /// worst `elites` of them all. Islands are what `--shard K/N` spreads over
    /// processes: shard K runs the islands whose index is K mod N.
    pub islands: usize,
    pub seed: u64,
}

impl Default for FalsifySettings {
    fn default() -> Self {
        FalsifySettings {
            budget: 2000,
            knot_period: 0.5,
            lipschitz: None,
            elites: 4,
            random_share: 0.4,
            anywhere: false,
            children_per_elite: 4,
            islands: 1,
            seed: 1,
        }
    }
}

impl FalsifySettings {
    pub fn builder() -> FalsifySettingsBuilder {
        FalsifySettingsBuilder(FalsifySettings::default())
    }

    fn validate(&self) -> Result<()> {
        let bad = |arg: &str, m: &str| Err(Error::argument(arg, m));
        if self.budget < 2 {
            return bad("budget", "must be >= 2");
        }
        if !(self.knot_period.is_finite() && self.knot_period > 0.0) {
            return bad("knot period", "must be a positive number of seconds");
        }
        if let Some(l) = self.lipschitz {
            if !(l.is_finite() && l >= 0.0) {
                return bad("lipschitz", "must be a finite number >= 0");
            }
        }
        if self.elites == 0 {
            return bad("elites", "must be >= 1");
        }
        if self.children_per_elite == 0 {
            return bad("children per elite", "must be >= 1");
        }
        if !(self.random_share > 0.0 && self.random_share <= 1.0) {
            return bad("random share", "must lie in (0, 1]");
        }
        if self.islands == 0 || self.budget / self.islands < 2 {
            return bad(
                "islands",
                &format!(
                    "must be >= 1, with a budget of at least 2 episodes each ({} for {})",
                    self.budget, self.islands
                ),
            );
        }
        Ok(())
    }
}

/// Builds [`FalsifySettings`] from the defaults.
pub struct FalsifySettingsBuilder(FalsifySettings);

impl FalsifySettingsBuilder {
    pub fn budget(mut self, v: usize) -> Self {
        self.0.budget = v;
        self
    }
    pub fn knot_period(mut self, v: f64) -> Self {
        self.0.knot_period = v;
        self
    }
    pub fn lipschitz(mut self, v: Option<f64>) -> Self {
        self.0.lipschitz = v;
        self
    }
    pub fn elites(mut self, v: usize) -> Self {
        self.0.elites = v;
        self
    }
    pub fn seed(mut self, v: u64) -> Self {
        self.0.seed = v;
        self
    }
    pub fn islands(mut self, v: usize) -> Self {
        self.0.islands = v;
        self
    }
    pub fn children_per_elite(mut self, v: usize) -> Self {
        self.0.children_per_elite = v;
        self
    }
    pub fn anywhere(mut self, v: bool) -> Self {
        self.0.anywhere = v;
        self
    }
    pub fn build(self) -> FalsifySettings {
        self.0
    }
}

/// One candidate: an initial state and the knots of the disturbance, per channel.
#[derive(Clone, Debug)]
struct Candidate {
    x0: Vec<f64>,
    knots: Vec<Vec<f64>>,
}

/// What one episode of a candidate did.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Outcome {
    /// [`Model::safe_set_margin`] of `x0`: `>= 0` where the guarantee applies.
    pub x0_margin: f64,
    pub end: EpisodeEnd,
    pub steps: usize,
    pub min_h: f64,
    /// Steps whose control violates some robust row by more than 1e-7.
    pub row_violations: usize,
    /// The largest `max_i (b_i - a_i . u)` over the episode (0 when none).
    pub max_row_violation: f64,
}

/// A replayable case: the initial state and the disturbance signal, with what they did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Finding {
    pub x0: Vec<f64>,
    /// The signal as `cbfd simulate --disturbance` takes it.
    pub disturbance: String,
    #[serde(flatten)]
    pub outcome: Outcome,
}

/// The result of a search.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FalsifyReport {
    /// Where the initial states were searched: `safe set` (X0 n C) or `X0`.
    pub region: String,
    pub evaluated: usize,
    /// Evaluated candidates that collided.
    pub collisions: usize,
    /// Evaluated candidates with at least one violated robust row.
    pub with_row_violations: usize,
    /// The refined elites, worst (smallest `min_h`) first; `findings[0]` is the worst case.
    pub findings: Vec<Finding>,
    /// The case with the largest robust-row violation, if any was violated.
    pub worst_row: Option<Finding>,
    /// The smallest `min_h` found after each stage (random search, then each generation).
    pub progress: Vec<f64>,
}

/// The search space of a model.
struct Space<'a> {
    sc: &'a Model,
    horizon: usize,
    anywhere: bool,
    knots: usize,
    step: [f64; MAX_DISTURBANCES],
    period: f64,
}

impl<'a> Space<'a> {
    fn new(sc: &'a Model, horizon: usize, s: &FalsifySettings) -> Result<Self> {
        let duration = horizon as f64 * sc.dt;
        let knots = (duration / s.knot_period).ceil() as usize + 1;
        let w = &sc.system.w_box;
        let mut step = [0.0; MAX_DISTURBANCES];
        for k in 0..w.dim {
            let width = w.upper[k] - w.lower[k];
            // The scenario's own rate bound when it sets one: the signals its rows
            // are robust to.
            let rate = sc.system.rate_bound[k];
            let default = if rate > 0.0 { rate } else { 2.0 * width };
            step[k] = s.lipschitz.unwrap_or(default) * s.knot_period;
        }
        let space = Space {
            sc,
            horizon,
            anywhere: s.anywhere,
            knots,
            step,
            period: s.knot_period,
        };
        if !s.anywhere {
            let probe = sc.sample_initial_states(4096, s.seed ^ 0x5afe);
            if !probe.iter().any(|x| space.admissible(x)) {
                return Err(Error::argument(
                    "region",
                    "no sampled state of X0 lies in the safe set C_1 n .. n C_m; \
                     search all of X0 instead",
                ));
            }
        }
        Ok(space)
    }

    fn admissible(&self, x0: &[f64]) -> bool {
        self.anywhere || self.sc.safe_set_margin(x0) >= 0.0
    }

    /// A state of `X0` (of the safe set, unless `anywhere`), by rejection.
    fn random_x0(&self, rng: &mut Xoshiro256PlusPlus) -> Vec<f64> {
        let mut x0 = self.sc.sample_initial_state(rng);
        for _ in 0..100_000 {
            if self.admissible(&x0) {
                break;
            }
            x0 = self.sc.sample_initial_state(rng);
        }
        x0
    }

    /// Clamps into `X0`, `W`, and the Lipschitz bound (a forward pass over the knots).
    fn project(&self, c: &mut Candidate) {
        let x0 = &self.sc.initial;
        for (i, v) in c.x0.iter_mut().enumerate() {
            *v = v.clamp(x0.lower[i], x0.upper[i]);
        }
        let w = &self.sc.system.w_box;
        for (k, ch) in c.knots.iter_mut().enumerate() {
            ch[0] = ch[0].clamp(w.lower[k], w.upper[k]);
            for j in 1..ch.len() {
                let prev = ch[j - 1];
                ch[j] = ch[j]
                    .clamp(prev - self.step[k], prev + self.step[k])
                    .clamp(w.lower[k], w.upper[k]);
            }
        }
    }

    /// A random candidate: a random walk, a ramp to a vertex of `W` held there, or
    /// switches between vertices as fast as the Lipschitz bound allows.
    fn random(&self, rng: &mut Xoshiro256PlusPlus) -> Candidate {
        let x0 = self.random_x0(rng);
        let w = &self.sc.system.w_box;
        let mode = rng.random_range(0..3u32);
        let knots = (0..w.dim)
            .map(|k| {
                let (lo, hi) = (w.lower[k], w.upper[k]);
                let pick =
                    |rng: &mut Xoshiro256PlusPlus| if rng.random_bool(0.5) { lo } else { hi };
                let mut ch = vec![0.0; self.knots];
                match mode {
                    0 => {
                        let mut v = rng.random_range(lo..=hi);
                        for c in ch.iter_mut() {
                            *c = v;
                            v += rng.random_range(-1.0..=1.0) * self.step[k];
                        }
                    }
                    1 => ch.fill(pick(rng)),
                    _ => {
                        let mut target = pick(rng);
                        for c in ch.iter_mut() {
                            if rng.random_bool(0.15) {
                                target = pick(rng);
                            }
                            *c = target;
                        }
                    }
                }
                ch
            })
            .collect();
        let mut c = Candidate { x0, knots };
        self.project(&mut c);
        c
    }

    /// A Gaussian-like perturbation of `c` with relative step `sigma`, projected back.
    fn mutate(&self, c: &Candidate, sigma: f64, rng: &mut Xoshiro256PlusPlus) -> Candidate {
        let mut out = c.clone();
        let x0b = &self.sc.initial;
        for (i, v) in out.x0.iter_mut().enumerate() {
            *v += sigma * (x0b.upper[i] - x0b.lower[i]) * normal(rng);
        }
        let w = &self.sc.system.w_box;
        for (k, ch) in out.knots.iter_mut().enumerate() {
            let width = w.upper[k] - w.lower[k];
            for v in ch.iter_mut() {
                *v += sigma * width * normal(rng);
            }
        }
        self.project(&mut out);
        if !self.admissible(&out.x0) {
            out.x0.clone_from(&c.x0);
        }
        out
    }

    fn spec(&self, c: &Candidate) -> DisturbanceSpec {
        DisturbanceSpec::Knots {
            period: self.period,
            values: c.knots.clone(),
        }
    }
}

fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    rng.sample(rand_distr::StandardNormal)
}

/// Runs `policy` from `x0` under `spec` and scores it.
pub fn evaluate_case(
    sc: &Model,
    horizon: usize,
    policy: &mut dyn Policy,
    x0: &[f64],
    spec: &DisturbanceSpec,
) -> Result<Outcome> {
    let (n, m) = (sc.system.n(), sc.system.m());
    let d = Disturbance::new(spec, &sc.system, 0)?;
    let (mut violations, mut worst) = (0usize, 0.0f64);
    let e = run_episode(sc, horizon, policy, d, x0, |r| {
        let v = sc.rows(&r.x[..n], true).violation(&r.u[..m]);
        if v > ROW_TOLERANCE {
            violations += 1;
            worst = worst.max(v);
        }
    });
    Ok(Outcome {
        x0_margin: sc.safe_set_margin(x0),
        end: e.end,
        steps: e.steps,
        min_h: e.min_h,
        row_violations: violations,
        max_row_violation: worst,
    })
}

/// Searches for the worst case of the policies `make_policy` builds (one per worker):
/// every island of `settings.islands`, merged ([`FalsifyReport::merge`]).
pub fn falsify<P: Policy>(
    sc: &Model,
    horizon: usize,
    make_policy: impl Fn() -> Result<P> + Sync,
    settings: &FalsifySettings,
) -> Result<FalsifyReport> {
    let islands = falsify_islands(sc, horizon, make_policy, settings, Shard::WHOLE)?;
    Ok(FalsifyReport::merge(&islands, settings.elites))
}

/// The islands `shard` holds, each with its index: a search with its share of the
/// budget (the remainder to the first ones) and its own seed. With one island, its
/// seed is `settings.seed` itself.
pub fn falsify_islands<P: Policy>(
    sc: &Model,
    horizon: usize,
    make_policy: impl Fn() -> Result<P> + Sync,
    settings: &FalsifySettings,
    shard: Shard,
) -> Result<Vec<(usize, FalsifyReport)>> {
    settings.validate()?;
    make_policy()?;
    let n = settings.islands;
    (0..n)
        .filter(|i| shard.holds(*i))
        .map(|i| {
            let (budget, seed) = piece(settings.budget, settings.seed, n, i);
            let island = FalsifySettings {
                budget,
                seed,
                islands: 1,
                ..settings.clone()
            };
            Ok((i, search(sc, horizon, &make_policy, &island)?))
        })
        .collect()
}

impl FalsifyReport {
    /// The islands of one search, in their order, as one report: counts added, the
    /// worst `elites` findings of them all (the earlier island's first on a tie), the
    /// largest row violation (the earlier island's on a tie), and the best `min_h`
    /// after each stage over the islands. One island's report is itself.
    pub fn merge(islands: &[(usize, FalsifyReport)], elites: usize) -> FalsifyReport {
        let mut order: Vec<&(usize, FalsifyReport)> = islands.iter().collect();
        order.sort_by_key(|(i, _)| *i);
        let mut findings: Vec<Finding> = order
            .iter()
            .flat_map(|(_, r)| r.findings.iter().cloned())
            .collect();
        findings.sort_by(|a, b| a.outcome.min_h.total_cmp(&b.outcome.min_h));
        findings.truncate(elites);
        let mut worst_row: Option<Finding> = None;
        for (_, r) in &order {
            if let Some(f) = &r.worst_row {
                if worst_row
                    .as_ref()
                    .is_none_or(|w| f.outcome.max_row_violation > w.outcome.max_row_violation)
                {
                    worst_row = Some(f.clone());
                }
            }
        }
        let stages = order
            .iter()
            .map(|(_, r)| r.progress.len())
            .max()
            .unwrap_or(0);
        let progress = (0..stages)
            .map(|k| {
                order
                    .iter()
                    .filter_map(|(_, r)| r.progress.get(k).or(r.progress.last()))
                    .fold(f64::INFINITY, |a, &b| a.min(b))
            })
            .collect();
        FalsifyReport {
            region: order
                .first()
                .map_or_else(String::new, |(_, r)| r.region.clone()),
            evaluated: order.iter().map(|(_, r)| r.evaluated).sum(),
            collisions: order.iter().map(|(_, r)| r.collisions).sum(),
            with_row_violations: order.iter().map(|(_, r)| r.with_row_violations).sum(),
            findings,
            worst_row,
            progress,
        }
    }
}

/// One island's search: random candidates, then the refinement of the best.
fn search<P: Policy>(
    sc: &Model,
    horizon: usize,
    make_policy: &(impl Fn() -> Result<P> + Sync),
    settings: &FalsifySettings,
) -> Result<FalsifyReport> {
    let space = Space::new(sc, horizon, settings)?;
    let evaluate = |cands: &[Candidate]| -> Vec<Outcome> {
        cands
            .par_iter()
            .map_init(
                || make_policy().expect("validated above"),
                |p, c| {
                    evaluate_case(sc, space.horizon, p, &c.x0, &space.spec(c))
                        .expect("projected candidates lie in X0 and W")
                },
            )
            .collect()
    };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(settings.seed);
    let mut evaluated: Vec<(Candidate, Outcome)> = Vec::with_capacity(settings.budget);

    // Random search.
    let n_random = ((settings.budget as f64 * settings.random_share).round() as usize)
        .clamp(settings.elites.min(settings.budget), settings.budget);
    let cands: Vec<Candidate> = (0..n_random).map(|_| space.random(&mut rng)).collect();
    let outs = evaluate(&cands);
    evaluated.extend(cands.into_iter().zip(outs));
    let mut order: Vec<usize> = (0..evaluated.len()).collect();
    order.sort_by(|&a, &b| evaluated[a].1.min_h.total_cmp(&evaluated[b].1.min_h));
    let mut elites: Vec<(Candidate, Outcome, f64)> = order
        .iter()
        .take(settings.elites)
        .map(|&i| (evaluated[i].0.clone(), evaluated[i].1, 0.1))
        .collect();
    let best_of =
        |e: &[(Candidate, Outcome, f64)]| e.iter().map(|e| e.1.min_h).fold(f64::INFINITY, f64::min);
    let mut progress = vec![best_of(&elites)];

    // Local refinement: every generation, `lambda` children per elite.
    let lambda = settings.children_per_elite;
    let mut left = settings.budget - evaluated.len();
    while left > 0 {
        let per = lambda.min(left.div_ceil(elites.len()));
        let mut children = Vec::new();
        let mut parent = Vec::new();
        for (e, (c, _, sigma)) in elites.iter().enumerate() {
            for _ in 0..per {
                if children.len() == left {
                    break;
                }
                children.push(space.mutate(c, *sigma, &mut rng));
                parent.push(e);
            }
        }
        let outs = evaluate(&children);
        left -= children.len();
        let mut improved = vec![false; elites.len()];
        for ((c, o), &e) in children.iter().zip(&outs).zip(&parent) {
            if o.min_h < elites[e].1.min_h {
                elites[e].0 = c.clone();
                elites[e].1 = *o;
                improved[e] = true;
            }
        }
        for (e, up) in elites.iter_mut().zip(improved) {
            e.2 = if up {
                (e.2 * 1.5).min(0.5)
            } else {
                (e.2 * 0.7).max(1e-3)
            };
        }
        evaluated.extend(children.into_iter().zip(outs));
        progress.push(best_of(&elites));
    }

    let finding = |c: &Candidate, o: &Outcome| Finding {
        x0: c.x0.clone(),
        disturbance: space.spec(c).to_string(),
        outcome: *o,
    };
    elites.sort_by(|a, b| a.1.min_h.total_cmp(&b.1.min_h));
    let worst_row = evaluated
        .iter()
        .filter(|(_, o)| o.row_violations > 0)
        .max_by(|a, b| a.1.max_row_violation.total_cmp(&b.1.max_row_violation))
        .map(|(c, o)| finding(c, o));
    Ok(FalsifyReport {
        region: if settings.anywhere { "X0" } else { "safe set" }.to_string(),
        evaluated: evaluated.len(),
        collisions: evaluated
            .iter()
            .filter(|(_, o)| o.end == EpisodeEnd::Collision)
            .count(),
        with_row_violations: evaluated
            .iter()
            .filter(|(_, o)| o.row_violations > 0)
            .count(),
        findings: elites.iter().map(|(c, o, _)| finding(c, o)).collect(),
        worst_row,
        progress,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::build_policy;
    use crate::policy::PolicyKind;
    use crate::scenario::Scenario;
    use std::sync::Arc;

    fn water() -> (Arc<Model>, usize) {
        let text = include_str!("../../config/water_vehicle.toml");
        let sc = Scenario::from_toml(text).unwrap();
        (sc.model, sc.run.horizon)
    }

    fn expert(kind: PolicyKind, model: &Arc<Model>) -> Result<Box<dyn Policy>> {
        build_policy(kind, model.clone(), None, None, 1.0, 0.0)
    }

    #[test]
    fn a_finding_replays_to_the_same_outcome() {
        let (sc, horizon) = water();
        let s = FalsifySettings::builder()
            .budget(24)
            .elites(2)
            .seed(5)
            .build();
        let mk = || expert(PolicyKind::Exact, &sc);
        let r = falsify(&sc, horizon, mk, &s).unwrap();
        assert_eq!(r.evaluated, 24);
        let f = &r.findings[0];
        let spec: DisturbanceSpec = f.disturbance.parse().unwrap();
        let mut p = mk().unwrap();
        let o = evaluate_case(&sc, horizon, &mut p, &f.x0, &spec).unwrap();
        assert_eq!(o.min_h.to_bits(), f.outcome.min_h.to_bits());
        assert_eq!(o.steps, f.outcome.steps);
        // The worst case is no better than any evaluated candidate's.
        assert!(r
            .findings
            .windows(2)
            .all(|w| w[0].outcome.min_h <= w[1].outcome.min_h));
        assert!(r.progress.windows(2).all(|w| w[1] <= w[0]));
    }

    #[test]
    fn candidates_stay_in_x0_w_and_the_lipschitz_bound() {
        let (sc, horizon) = water();
        let s = FalsifySettings::builder().lipschitz(Some(0.1)).build();
        let space = Space::new(&sc, horizon, &s).unwrap();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        for i in 0..200 {
            let mut c = space.random(&mut rng);
            if i % 2 == 1 {
                c = space.mutate(&c, 0.5, &mut rng);
            }
            assert!(sc.initial.contains(&c.x0));
            assert!(sc.safe_set_margin(&c.x0) >= 0.0);
            for ch in &c.knots {
                assert_eq!(ch.len(), space.knots);
                assert!(ch.iter().all(|v| (-0.1..=0.1).contains(v)));
                assert!(ch
                    .windows(2)
                    .all(|w| (w[1] - w[0]).abs() <= 0.1 * 0.5 + 1e-12));
            }
        }
    }

    #[test]
    fn the_falsifier_erodes_the_nominal_margin_more_than_the_robust_one() {
        // Ignoring w, the standard HOCBF leaves no margin for it: the same search
        // brings it much closer to an obstacle, and its controls violate the robust
        // rows in most episodes, where the robust expert violates them in few.
        let (sc, horizon) = water();
        let s = FalsifySettings::builder().budget(160).seed(2).build();
        let nominal = falsify(&sc, horizon, || expert(PolicyKind::NominalQp, &sc), &s).unwrap();
        let robust = falsify(&sc, horizon, || expert(PolicyKind::Exact, &sc), &s).unwrap();
        assert_eq!(robust.collisions, 0);
        let (hn, hr) = (
            nominal.findings[0].outcome.min_h,
            robust.findings[0].outcome.min_h,
        );
        assert!(hr > 0.0 && hn < 0.5 * hr, "nominal {hn}, robust {hr}");
        assert!(nominal.with_row_violations > 4 * robust.with_row_violations.max(1));
    }

    #[test]
    fn bad_settings_name_their_argument() {
        let (sc, horizon) = water();
        let s = FalsifySettings::builder().knot_period(0.0).build();
        let e = falsify(&sc, horizon, || expert(PolicyKind::Exact, &sc), &s).unwrap_err();
        assert!(e.to_string().starts_with("knot period: "), "{e}");
    }

    #[test]
    fn the_search_is_the_same_on_one_thread_and_on_four() {
        let (sc, horizon) = water();
        let s = FalsifySettings::builder()
            .budget(60)
            .elites(3)
            .seed(9)
            .build();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let r = pool
                .install(|| falsify(&sc, horizon, || expert(PolicyKind::Exact, &sc), &s))
                .unwrap();
            serde_json::to_string(&r).unwrap()
        };
        assert_eq!(run(1), run(4));
    }
}
