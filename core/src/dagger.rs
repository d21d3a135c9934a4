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
//! each new network but the last is handed to the [falsifier](crate::falsify): its
//! worst cases' initial states join `X0^s`, and the states the network flew through
//! in them, labelled by `pi*`, join `D` before the next iteration.

use crate::disturbance::{Disturbance, DisturbanceSpec};
use crate::error::{Error, Result};
use crate::falsify::{falsify, FalsifySettings, Finding};
use crate::limits::*;
use crate::nn::{MixPolicy, Mlp, NnPolicy};
use crate::policy::{ExpertPolicy, Policy};
use crate::scenario::Scenario;
use crate::simulate::{episode_seed, run_episode, EpisodeEnd};
use crate::train::{train, Dataset, TrainReport};
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// Rolls out `beta pi* + (1 - beta) pi^` and labels every visited state with `pi*`.
pub trait Env {
    fn rollouts(&mut self, x0s: &[Vec<f64>], beta: f64, nn: Option<Arc<Mlp>>) -> Result<Dataset>;
}

/// Parallel in-process rollouts (rayon), the same stepper as everywhere.
pub struct InProcessEnv {
    pub scenario: Arc<Scenario>,
    pub disturbance: DisturbanceSpec,
    pub horizon: usize,
    pub subsample: usize,
    pub seed: u64,
    calls: u64,
}

impl InProcessEnv {
    pub fn new(scenario: Arc<Scenario>) -> Result<Self> {
        let cfg = &scenario.dagger;
        let horizon = cfg.horizon_s.map_or(scenario.horizon, |h| {
            (h / scenario.dt).round().max(1.0) as usize
        });
        Ok(InProcessEnv {
            disturbance: cfg.disturbance.parse()?,
            horizon,
            subsample: cfg.subsample,
            seed: cfg.seed,
            scenario,
            calls: 0,
        })
    }
}

impl Env for InProcessEnv {
    fn rollouts(&mut self, x0s: &[Vec<f64>], beta: f64, nn: Option<Arc<Mlp>>) -> Result<Dataset> {
        self.calls += 1;
        let mut sc = (*self.scenario).clone();
        sc.horizon = self.horizon;
        let sc = Arc::new(sc);
        let (n, m) = (sc.system.n(), sc.system.m());
        MixPolicy::new(sc.clone(), nn.clone(), beta)?;
        Disturbance::new(&self.disturbance, &sc.system.w_box, 0)?;
        let call = self.calls;
        let parts: Vec<Dataset> = x0s
            .par_iter()
            .enumerate()
            .map(|(i, x0)| {
                let mut p = MixPolicy::new(sc.clone(), nn.clone(), beta).expect("validated above");
                let d = Disturbance::new(
                    &self.disturbance,
                    &sc.system.w_box,
                    episode_seed(self.seed ^ call, i),
                )
                .expect("validated above");
                let mut data = Dataset::new(n, m);
                let mut k = 0usize;
                run_episode(&sc, &mut p, d, x0, |r| {
                    if k.is_multiple_of(self.subsample) {
                        let label = r.label.expect("the mixture labels every state");
                        data.push(&r.x[..n], &label[..m]);
                    }
                    k += 1;
                });
                data
            })
            .collect();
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
    /// Fewer collisions, then more reached, then closer imitation.
    pub fn better_than(&self, o: &Validation) -> bool {
        (self.collisions, std::cmp::Reverse(self.reached))
            .cmp(&(o.collisions, std::cmp::Reverse(o.reached)))
            .then(self.imitation_rmse.total_cmp(&o.imitation_rmse))
            .is_lt()
    }
}

/// Runs the NN from each held-out state under `disturbance` and compares it with the expert.
pub fn validate(
    sc: &Arc<Scenario>,
    mlp: &Arc<Mlp>,
    x0s: &[Vec<f64>],
    disturbance: &DisturbanceSpec,
    seed: u64,
) -> Result<Validation> {
    let m = sc.system.m();
    let kind = if m == 1 { "exact" } else { "qp" };
    Disturbance::new(disturbance, &sc.system.w_box, 0)?;
    let per: Vec<(EpisodeEnd, f64, f64, usize)> = x0s
        .par_iter()
        .enumerate()
        .map(|(i, x0)| {
            let mut p = NnPolicy { mlp: mlp.clone() };
            let mut expert: ExpertPolicy = crate::policy::expert(kind, sc.clone()).expect("valid");
            let d = Disturbance::new(disturbance, &sc.system.w_box, episode_seed(seed, i))
                .expect("validated");
            let (mut se, mut k) = (0.0, 0usize);
            let e = run_episode(sc, &mut p, d, x0, |r| {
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
    sc.sample_initial_states(sc.dagger.validation_states, sc.dagger.seed ^ 0x7a11d)
}

/// Runs (or resumes) Algorithm 1. Returns the final state; the best network is the
/// one whose report is best by [`Validation::better_than`].
pub fn run(
    sc: &Arc<Scenario>,
    env: &mut dyn Env,
    resume: Option<DaggerState>,
    observer: &mut dyn Observer,
) -> Result<DaggerState> {
    let cfg = &sc.dagger;
    let val_x0 = validation_states(sc);
    let val_dist: DisturbanceSpec = "random".parse()?;
    let (n, m) = (sc.system.n(), sc.system.m());
    let mut state = match resume {
        Some(s) => s,
        None => DaggerState {
            x0s: sc.sample_initial_states(cfg.initial_states, cfg.seed),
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
        let new = env.rollouts(&state.x0s, beta, nn.clone())?;
        state.dataset.extend(&new);
        observer.on_stage(&format!(
            "iteration {i}: training pi^_{} on {} samples",
            i + 1,
            state.dataset.len()
        ));
        let seed = sc.nn.seed.wrapping_add(i as u64);
        let (mut mlp, rep): (Mlp, TrainReport) = {
            let mut cb = |e: usize, t: f64, v: f64| observer.on_epoch(e, t, v);
            train(sc, &state.dataset, &sc.nn, nn.as_deref(), seed, &mut cb)?
        };
        mlp.iteration = i + 1;
        let mlp_arc = Arc::new(mlp.clone());
        observer.on_stage(&format!("iteration {i}: validating pi^_{}", i + 1));
        let validation = validate(sc, &mlp_arc, &val_x0, &val_dist, cfg.seed ^ 0xba5e)?;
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
            wall_s: t0.elapsed().as_secs_f64(),
        });
        observer.on_network(&state, &mlp)?;
    }
    Ok(state)
}

/// The falsifier's worst cases against `mlp` (from all of `X0`, like the rollouts),
/// each with the teacher's labels along the trajectory the network flew in it.
fn counterexamples(
    sc: &Arc<Scenario>,
    mlp: &Arc<Mlp>,
    seed: u64,
) -> Result<Vec<(Finding, Dataset)>> {
    let cfg = &sc.dagger;
    let settings = FalsifySettings::builder()
        .budget(cfg.falsify_budget)
        .elites(cfg.counterexamples)
        .anywhere(true)
        .seed(seed)
        .build();
    let report = falsify(sc, || Ok(NnPolicy { mlp: mlp.clone() }), &settings)?;
    let (n, m) = (sc.system.n(), sc.system.m());
    report
        .findings
        .into_par_iter()
        .map(|f| {
            let spec: DisturbanceSpec = f.disturbance.parse()?;
            let d = Disturbance::new(&spec, &sc.system.w_box, 0)?;
            // beta = 0: the network flies, the teacher labels.
            let mut p = MixPolicy::new(sc.clone(), Some(mlp.clone()), 0.0)?;
            let mut data = Dataset::new(n, m);
            let mut k = 0usize;
            run_episode(sc, &mut p, d, &f.x0, |r| {
                if k.is_multiple_of(cfg.subsample) {
                    let label = r.label.expect("the mixture labels every state");
                    data.push(&r.x[..n], &label[..m]);
                }
                k += 1;
            });
            Ok((f, data))
        })
        .collect()
}

/// The index (into `reports`) of the best network.
pub fn best(reports: &[IterationReport]) -> Option<usize> {
    (0..reports.len()).reduce(|a, b| {
        if reports[b].validation.better_than(&reports[a].validation) {
            b
        } else {
            a
        }
    })
}
