//! Algorithm 1 of the paper (DAgger with the CBF-QP as the expert), over an
//! [`Env`] that rolls out policies: in process ([`InProcessEnv`]) or through the
//! daemon (the `cbfd dagger` client). Both run this one algorithm.
//!
//! ```text
//! X0^s <- sample X0;  D <- {(x, pi*(x))} over rollouts of pi_0 = pi*;  train pi^_1 on D
//! for i = 1..N:  beta = p^i
//!     roll out pi_i = beta pi* + (1 - beta) pi^_i from X0^s;  D_i = {(x, pi*(x))}
//!     D <- D u D_i;  train pi^_{i+1} on D
//! return the best pi^_i on validation
//! ```
//!
//! The paper's loop retrains "pi^_i" at the end of iteration i; here each iteration
//! trains a new network, so there are N + 1 of them, each validated.
//!
//! With `dagger.falsify_budget > 0` (beyond the paper; its conclusion proposes it),
//! each new network but the last is handed to the [falsifier](cbfd_core::falsify): its
//! worst cases' initial states join `X0^s`, and the states the network flew through
//! in them, labelled by `pi*`, join `D` before the next iteration.
//!
//! With `dagger.certify_boxes > 0`, each new network is also certified
//! ([`cbfd_core::certify`]) over the scenario's region: its verified share is reported,
//! and (but for the last) the witness states of its falsified boxes and
//! [`STATES_PER_FALSIFIED_BOX`] more drawn in each, labelled by `pi*`, join `D`
//! (counterexample-guided DAgger).

use crate::train::{train, Dataset, TrainReport};
use cbfd_core::certify::{certify, scenario_region, CertifySettings};
use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::error::{Error, Result};
use cbfd_core::falsify::{falsify, FalsifySettings, Finding};
use cbfd_core::limits::*;
use cbfd_core::model::Model;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::{ExpertPolicy, Policy, PolicyKind};
use cbfd_core::policy::{MixPolicy, NnPolicy};
use cbfd_core::scenario::{Scenario, Select};
use cbfd_core::shard::episode_seed;
use cbfd_core::simulate::{run_episode, EpisodeEnd, StepRecord};
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// Rolls out `beta pi* + (1 - beta) pi^` and labels every visited state with `pi*`.
/// Every implementation must give, for the same arguments, the same data as
/// [`InProcessEnv`]: each episode is [`Rollouts::episode`]'s function of its
/// `(iteration, index)`, whatever runs it.
pub trait Env {
    fn rollouts(
        &mut self,
        iteration: usize,
        x0s: &[Vec<f64>],
        beta: f64,
        nn: Option<Arc<Mlp>>,
    ) -> Result<Dataset>;
}

/// What DAgger's rollouts are, apart from the policy: the one definition that the
/// in-process and the daemon environments share.
#[derive(Clone, Debug)]
pub struct Rollouts {
    pub model: Arc<Model>,
    /// The teacher `pi*`: the model, its circles grown by `dagger.label_margin`.
    pub teacher: Arc<Model>,
    pub horizon: usize,
    pub disturbance: DisturbanceSpec,
    pub subsample: usize,
    pub seed: u64,
}

impl Rollouts {
    pub fn new(sc: &Scenario) -> Result<Self> {
        let cfg = &sc.run.dagger;
        Disturbance::new(&cfg.disturbance, &sc.model.system, 0)?;
        Ok(Rollouts {
            teacher: Arc::new(sc.model.with_label_margin(cfg.label_margin)),
            model: sc.model.clone(),
            horizon: sc.run.dagger_horizon(sc.model.dt),
            disturbance: cfg.disturbance.clone(),
            subsample: cfg.subsample,
            seed: cfg.seed,
        })
    }

    /// The disturbance seed of episode `index` of DAgger iteration `iteration`.
    pub fn episode_seed(&self, iteration: usize, index: usize) -> u64 {
        episode_seed(self.seed.wrapping_add(iteration as u64), index)
    }

    /// The disturbance of that episode.
    pub fn disturbance(&self, iteration: usize, index: usize) -> Disturbance {
        Disturbance::new(
            &self.disturbance,
            &self.model.system,
            self.episode_seed(iteration, index),
        )
        .expect("validated in Rollouts::new")
    }

    /// One labelled rollout in process.
    pub fn episode(
        &self,
        iteration: usize,
        index: usize,
        x0: &[f64],
        beta: f64,
        nn: Option<Arc<Mlp>>,
    ) -> Result<Dataset> {
        let mut policy = MixPolicy::new(self.teacher.clone(), nn, beta)?;
        let mut labels = Labels::new(&self.model, self.subsample);
        run_episode(
            &self.model,
            self.horizon,
            &mut policy,
            self.disturbance(iteration, index),
            x0,
            |r| labels.step(r),
        );
        Ok(labels.data)
    }
}

/// The labels of one rollout, one visited state in `subsample` kept.
pub struct Labels {
    n: usize,
    m: usize,
    subsample: usize,
    seen: usize,
    pub data: Dataset,
}

impl Labels {
    pub fn new(model: &Model, subsample: usize) -> Self {
        let (n, m) = (model.system.n(), model.system.m());
        Labels {
            n,
            m,
            subsample,
            seen: 0,
            data: Dataset::new(n, m),
        }
    }

    /// Takes the state before a step and the teacher's label of it.
    pub fn push(&mut self, x: &[f64], label: &[f64]) {
        if self.seen.is_multiple_of(self.subsample) {
            self.data.push(&x[..self.n], &label[..self.m]);
        }
        self.seen += 1;
    }

    fn step(&mut self, r: &StepRecord) {
        let label = r.label.expect("the mixture labels every state");
        self.push(&r.x, &label);
    }
}

/// Parallel in-process rollouts (rayon), the same stepper as everywhere.
pub struct InProcessEnv {
    pub rollouts: Rollouts,
}

impl InProcessEnv {
    pub fn new(sc: &Scenario) -> Result<Self> {
        Ok(InProcessEnv {
            rollouts: Rollouts::new(sc)?,
        })
    }
}

impl Env for InProcessEnv {
    fn rollouts(
        &mut self,
        iteration: usize,
        x0s: &[Vec<f64>],
        beta: f64,
        nn: Option<Arc<Mlp>>,
    ) -> Result<Dataset> {
        let r = &self.rollouts;
        let parts: Vec<Dataset> = x0s
            .par_iter()
            .enumerate()
            .map(|(i, x0)| r.episode(iteration, i, x0, beta, nn.clone()))
            .collect::<Result<_>>()?;
        let (n, m) = (r.model.system.n(), r.model.system.m());
        let mut all = Dataset::new(n, m);
        for p in &parts {
            all.extend(p);
        }
        Ok(all)
    }
}

/// Validation of one network on held-out initial states.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct Validation {
    pub episodes: usize,
    pub reached: usize,
    pub collisions: usize,
    pub min_h: f64,
    /// RMSE between the NN and the expert over the states the NN visited.
    pub imitation_rmse: f64,
}

impl Validation {
    pub fn reach_rate(&self) -> f64 {
        self.reached as f64 / self.episodes.max(1) as f64
    }
}

/// Runs the NN from each held-out state under `disturbance` and compares it with the expert.
pub fn validate(
    sc: &Arc<Model>,
    horizon: usize,
    mlp: &Arc<Mlp>,
    x0s: &[Vec<f64>],
    disturbance: &DisturbanceSpec,
    seed: u64,
) -> Result<Validation> {
    let m = sc.system.m();
    let kind = PolicyKind::Exact;
    Disturbance::new(disturbance, &sc.system, 0)?;
    let per: Vec<(EpisodeEnd, f64, f64, usize)> = x0s
        .par_iter()
        .enumerate()
        .map(|(i, x0)| {
            let mut p = NnPolicy { mlp: mlp.clone() };
            let mut expert = ExpertPolicy::new(sc.clone(), kind).expect("an expert for the model");
            let d = Disturbance::new(disturbance, &sc.system, episode_seed(seed, i))
                .expect("validated");
            let (mut se, mut k) = (0.0, 0usize);
            let e = run_episode(sc, horizon, &mut p, d, x0, |r| {
                let mut ue = [0.0; MAX_INPUTS];
                expert.control(&r.x[..sc.system.n()], &mut ue[..m]);
                se += (0..m).map(|j| (ue[j] - r.u[j]).powi(2)).sum::<f64>();
                k += m;
            });
            (e.end, e.min_h, se, k)
        })
        .collect();
    let (se, k): (f64, usize) = per.iter().fold((0.0, 0), |a, p| (a.0 + p.2, a.1 + p.3));
    Ok(Validation {
        episodes: x0s.len(),
        reached: per.iter().filter(|p| p.0 == EpisodeEnd::Goal).count(),
        collisions: per.iter().filter(|p| p.0 == EpisodeEnd::Collision).count(),
        min_h: per.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
        imitation_rmse: (se / k.max(1) as f64).sqrt(),
    })
}

/// One row of the per-iteration table.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct IterationReport {
    /// `i` of pi^_i: the network trained at the end of iteration i - 1.
    pub network: usize,
    /// The beta of the rollouts whose data it was trained on (1 for the first).
    pub beta: f64,
    pub dataset_size: usize,
    pub new_samples: usize,
    pub epochs: usize,
    pub train_loss: f64,
    pub val_loss: f64,
    pub validation: Validation,
    /// Samples the falsifier's counterexamples against this network added to `D`.
    #[serde(default)]
    pub counterexample_samples: usize,
    /// The smallest `min_h` the falsifier found against this network (null: not run).
    #[serde(default)]
    pub falsified_min_h: Option<f64>,
    /// The verified share of the robust safe volume of the certificate's default
    /// region (null: not certified, `dagger.certify_boxes = 0`).
    #[serde(default)]
    pub certified: Option<f64>,
    /// Its falsified share (null: not certified).
    #[serde(default)]
    pub falsified: Option<f64>,
    /// Samples the certificate's witnesses against this network added to `D`.
    #[serde(default)]
    pub witness_samples: usize,
    /// Of `wall_s`, the rollouts of the iteration (the part the daemon runs).
    #[serde(default)]
    pub rollouts_s: f64,
    pub wall_s: f64,
}

/// What a run keeps between iterations; enough to resume.
#[derive(Clone, Debug)]
pub struct DaggerState {
    pub x0s: Vec<Vec<f64>>,
    pub dataset: Dataset,
    /// The latest network and all reports so far.
    pub latest: Option<Arc<Mlp>>,
    pub reports: Vec<IterationReport>,
}

/// Where the algorithm reports and saves; the client does the I/O.
pub trait Observer {
    /// After each network is trained and validated (`reports.last()` is its row).
    fn on_network(&mut self, state: &DaggerState, mlp: &Mlp) -> Result<()>;
    fn on_stage(&mut self, _message: &str) {}
    fn on_epoch(&mut self, _epoch: usize, _train: f64, _val: f64) {}
}

/// The held-out initial states of validation (disjoint seed from X0^s).
pub fn validation_states(sc: &Scenario) -> Vec<Vec<f64>> {
    let cfg = &sc.run.dagger;
    sc.model
        .sample_initial_states(cfg.validation_states, cfg.seed ^ 0x7a11d)
}

/// Runs (or resumes) Algorithm 1. Returns the final state; the best network is the
/// one whose report is best by [`IterationReport::better_than`] (`dagger.select`).
pub fn run(
    sc: &Scenario,
    env: &mut dyn Env,
    resume: Option<DaggerState>,
    observer: &mut dyn Observer,
) -> Result<DaggerState> {
    let cfg = &sc.run.dagger;
    let model = &sc.model;
    let val_x0 = validation_states(sc);
    let val_dist = DisturbanceSpec::Random;
    let (n, m) = (model.system.n(), model.system.m());
    let mut state = match resume {
        Some(s) => s,
        None => DaggerState {
            x0s: model.sample_initial_states(cfg.initial_states, cfg.seed),
            dataset: Dataset::new(n, m),
            latest: None,
            reports: Vec::new(),
        },
    };
    // Network k (1-based) is trained after the rollouts of iteration k - 1.
    let start = state.reports.len();
    for i in start..=cfg.iterations {
        let t0 = std::time::Instant::now();
        let beta = if i == 0 { 1.0 } else { cfg.p.powi(i as i32) };
        observer.on_stage(&format!(
            "iteration {i}: rollouts of {} from {} states",
            if i == 0 {
                "pi*".to_string()
            } else {
                format!("{beta:.4} pi* + {:.4} pi^_{i}", 1.0 - beta)
            },
            state.x0s.len()
        ));
        let nn = if i == 0 { None } else { state.latest.clone() };
        if i > 0 && nn.is_none() {
            return Err(Error::Training("resume state has no network".into()));
        }
        let new = env.rollouts(i, &state.x0s, beta, nn.clone())?;
        let rollouts_s = t0.elapsed().as_secs_f64();
        state.dataset.extend(&new);
        observer.on_stage(&format!(
            "iteration {i}: training pi^_{} on {} samples",
            i + 1,
            state.dataset.len()
        ));
        let seed = sc.run.nn.seed.wrapping_add(i as u64);
        let (mut mlp, rep): (Mlp, TrainReport) = {
            let mut cb = |e: usize, t: f64, v: f64| observer.on_epoch(e, t, v);
            train(
                model,
                &state.dataset,
                &sc.run.nn,
                nn.as_deref().filter(|_| cfg.warm_start),
                seed,
                &mut cb,
            )?
        };
        mlp.iteration = i + 1;
        let mlp_arc = Arc::new(mlp.clone());
        observer.on_stage(&format!("iteration {i}: validating pi^_{}", i + 1));
        let validation = validate(
            model,
            sc.run.horizon,
            &mlp_arc,
            &val_x0,
            &val_dist,
            cfg.seed ^ 0xba5e,
        )?;
        mlp.metrics = serde_json::to_string(&validation).unwrap_or_default();
        let mlp_arc = Arc::new(mlp.clone());
        let (mut counter_samples, mut falsified_min_h) = (0, None);
        if cfg.falsify_budget > 0 && i < cfg.iterations {
            observer.on_stage(&format!("iteration {i}: falsifying pi^_{}", i + 1));
            let found = counterexamples(sc, &mlp_arc, cfg.seed.wrapping_add(i as u64))?;
            falsified_min_h = found.first().map(|f| f.0.outcome.min_h);
            for (f, data) in &found {
                state.x0s.push(f.x0.clone());
                counter_samples += data.len();
                state.dataset.extend(data);
            }
        }
        let (mut certified, mut falsified, mut witness_samples) = (None, None, 0);
        if cfg.certify_boxes > 0 {
            observer.on_stage(&format!("iteration {i}: certifying pi^_{}", i + 1));
            let settings = CertifySettings {
                max_boxes: cfg.certify_boxes,
                seed: cfg.seed.wrapping_add(i as u64),
                max_witnesses: 500,
                ..Default::default()
            };
            let report = certify(&sc.model, &mlp_arc, &scenario_region(sc), &settings)?;
            certified = Some(report.verified);
            falsified = Some(report.falsified);
            if i < cfg.iterations {
                witness_samples = label_certificate_states(
                    sc,
                    &report,
                    cfg.layer_samples,
                    cfg.seed.wrapping_add(i as u64),
                    &mut state.dataset,
                )?;
            }
        }
        state.latest = Some(mlp_arc);
        state.reports.push(IterationReport {
            network: i + 1,
            beta,
            dataset_size: state.dataset.len(),
            new_samples: new.len(),
            epochs: rep.epochs,
            train_loss: rep.train_loss,
            val_loss: rep.val_loss,
            validation,
            counterexample_samples: counter_samples,
            falsified_min_h,
            certified,
            falsified,
            witness_samples,
            rollouts_s,
            wall_s: t0.elapsed().as_secs_f64(),
        });
        observer.on_network(&state, &mlp)?;
    }
    Ok(state)
}

/// The teacher of the rollouts (the model, or its cautious copy).
fn rollouts_teacher(sc: &Scenario) -> Result<Arc<Model>> {
    Ok(Rollouts::new(sc)?.teacher)
}

/// States drawn in each falsified box besides its witness: one sample among hundreds
/// of thousands does not move the fit, a cluster where the rows are narrow does.
pub const STATES_PER_FALSIFIED_BOX: usize = 16;

/// Adds to `D` the witness of each falsified box, [`STATES_PER_FALSIFIED_BOX`]
/// states of `K` drawn in it, and `layer_samples` states of `K` drawn over the
/// certificate's layers (a box chosen by its volume in the layers, then a state in it;
/// never in a proven-infeasible box, where no label meets the rows), each labelled by
/// the teacher; where the teacher's rows (grown by `dagger.label_margin`) admit no
/// control, by the model's own expert, whose rows are the ones the certificate checks.
/// Returns the samples added.
fn label_certificate_states(
    sc: &Scenario,
    report: &cbfd_core::certify::CertifyReport,
    layer_samples: usize,
    seed: u64,
    dataset: &mut Dataset,
) -> Result<usize> {
    use cbfd_core::certify::{Leaf, Verdict};
    use cbfd_core::qp::QpStatus;
    use rand::distr::weighted::WeightedIndex;
    use rand::{RngExt, SeedableRng};
    let model = &sc.model;
    let m = model.system.m();
    let mut teacher = ExpertPolicy::new(rollouts_teacher(sc)?, PolicyKind::Exact)?;
    let mut expert = ExpertPolicy::new(model.clone(), PolicyKind::Exact)?;
    let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xce91);
    let mut label = |x: &[f64]| {
        let mut u = [0.0; MAX_INPUTS];
        if teacher.control(x, &mut u[..m]).status != QpStatus::Solved {
            expert.control(x, &mut u[..m]);
        }
        dataset.push_from_layers(x, &u[..m]);
    };
    let mut added = 0;
    for w in &report.witnesses {
        label(&w.state);
        added += 1;
    }
    let draw = |leaf: &Leaf, rng: &mut rand::rngs::Xoshiro256PlusPlus| -> Vec<f64> {
        leaf.lower
            .iter()
            .zip(&leaf.upper)
            .map(|(lo, hi)| {
                if lo < hi {
                    rng.random_range(*lo..*hi)
                } else {
                    *lo
                }
            })
            .collect()
    };
    // The certificate's set: the rows are asked on all of K.
    let in_k = |x: &[f64]| model.union_set_margin(x) >= 0.0;
    for leaf in report
        .leaves
        .iter()
        .filter(|l| l.verdict == Verdict::Falsified)
    {
        for _ in 0..STATES_PER_FALSIFIED_BOX {
            let x = draw(leaf, &mut rng);
            if in_k(&x) {
                label(&x);
                added += 1;
            }
        }
    }
    if layer_samples > 0 {
        let weight = |l: &Leaf| {
            if l.verdict == Verdict::ProvenInfeasible {
                return 0.0;
            }
            let volume: f64 = l
                .lower
                .iter()
                .zip(&l.upper)
                .map(|(lo, hi)| hi - lo)
                .product();
            volume * l.safe_share
        };
        // No box in the layers (all cleared or outside): nothing to draw.
        if let Ok(pick) = WeightedIndex::new(report.leaves.iter().map(weight)) {
            // Draws outside K are retried, up to a bound (K may be thin in a box).
            let mut drawn = 0;
            for _ in 0..4 * layer_samples {
                if drawn == layer_samples {
                    break;
                }
                let x = draw(&report.leaves[rng.sample(&pick)], &mut rng);
                if in_k(&x) {
                    label(&x);
                    drawn += 1;
                }
            }
            added += drawn;
        }
    }
    Ok(added)
}

/// The falsifier's worst cases against `mlp` (from all of `X0`, like the rollouts),
/// each with the teacher's labels along the trajectory the network flew in it.
fn counterexamples(sc: &Scenario, mlp: &Arc<Mlp>, seed: u64) -> Result<Vec<(Finding, Dataset)>> {
    let cfg = &sc.run.dagger;
    let rollouts = Rollouts::new(sc)?;
    let settings = FalsifySettings::builder()
        .budget(cfg.falsify_budget)
        .elites(cfg.counterexamples)
        .anywhere(true)
        .seed(seed)
        .build();
    let report = falsify(
        &sc.model,
        sc.run.horizon,
        || Ok(NnPolicy { mlp: mlp.clone() }),
        &settings,
    )?;
    report
        .findings
        .into_par_iter()
        .map(|f| {
            let spec: DisturbanceSpec = f.disturbance.parse()?;
            let d = Disturbance::new(&spec, &sc.model.system, 0)?;
            // beta = 0: the network flies, the teacher labels, over the same
            // horizon the falsifier searched.
            let mut p = MixPolicy::new(rollouts.teacher.clone(), Some(mlp.clone()), 0.0)?;
            let mut labels = Labels::new(&sc.model, cfg.subsample);
            run_episode(&sc.model, sc.run.horizon, &mut p, d, &f.x0, |r| {
                labels.step(r)
            });
            Ok((f, labels.data))
        })
        .collect()
}

/// The index (into `reports`) of the best network by `select`.
pub fn best(reports: &[IterationReport], select: Select) -> Option<usize> {
    (0..reports.len()).reduce(|a, b| {
        if reports[b].better_than(&reports[a], select) {
            b
        } else {
            a
        }
    })
}

impl IterationReport {
    /// Fewer collisions, then more reached, then (by the certificate) a smaller
    /// falsified share, then closer imitation.
    pub fn better_than(&self, o: &IterationReport, select: Select) -> bool {
        let (v, w) = (&self.validation, &o.validation);
        let falsified = |r: &IterationReport| match select {
            Select::Certificate => r.falsified.unwrap_or(0.0),
            Select::Validation => 0.0,
        };
        (v.collisions, std::cmp::Reverse(v.reached))
            .cmp(&(w.collisions, std::cmp::Reverse(w.reached)))
            .then(falsified(self).total_cmp(&falsified(o)))
            .then(v.imitation_rmse.total_cmp(&w.imitation_rmse))
            .is_lt()
    }
}
