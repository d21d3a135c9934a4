//! Scenario files (TOML): a [`Model`] (the system, its barriers, `W`, `U`, `X0`, the
//! goal, the reference controller, `dt`) and the [`RunSettings`] (horizon, seed,
//! DAgger, the network). The file is read into typed specs (an enum per `kind`,
//! unknown keys refused), then checked; every error names its full key path.

use crate::barrier::{Barrier, RowsTape, Shape};
use crate::disturbance::DisturbanceSpec;
use crate::error::{Error, Result};
use crate::expr::{Names, Program, Smoothness};
use crate::limits::*;
use crate::model::{Goal, Model};
use crate::nn::Activation;
use crate::reference::Reference;
use crate::system::{BoxSet, Dynamics, System};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::sync::Arc;

/// The training loss.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Robust to the expert's rare huge controls.
    Huber,
    Mse,
}

/// Which network of a DAgger run is its best.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Select {
    /// Fewest collisions on the held-out states, then most goals reached, then the
    /// smallest imitation error (the paper returns the best on validation).
    #[default]
    Validation,
    /// As `validation`, with the certificate's falsified share (the smaller first)
    /// before the imitation error; the same as `validation` without `certify_boxes`.
    Certificate,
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
    #[serde(deserialize_with = "from_text")]
    pub disturbance: DisturbanceSpec,
    /// Added to every circle's `radius_sq` for the teacher only: the NN imitates a
    /// slightly more cautious expert, so that its imitation error is not a collision.
    pub label_margin: f64,
    /// Episodes the falsifier may run against each new network (0: off, the paper's
    /// algorithm). Its worst cases are labelled by the expert and added to `D`, and
    /// their initial states to `X0^s` (the paper's conclusion proposes this).
    pub falsify_budget: usize,
    /// How many worst cases each falsifier run contributes.
    pub counterexamples: usize,
    /// Boxes `cbfd certify` may spend on each new network (0: off). The witnesses of
    /// its falsified boxes, labelled by the expert, join `D` (counterexample-guided
    /// DAgger), and the verified share is reported per network.
    pub certify_boxes: usize,
    /// States drawn in each certificate's layers (beyond its falsified boxes), labelled
    /// by the expert, that join `D` (0: off; needs `certify_boxes`). DAgger's rollouts
    /// from `X0` visit few of the approaches to the obstacles the certificate asks about.
    pub layer_samples: usize,
    /// Whether network `i + 1` starts training from network `i`'s weights and scaling
    /// (`true`), or from the seeded initialization on `D` alone (`false`, Algorithm 1
    /// as printed). A warm start converges in fewer epochs, but it can hold a network
    /// in the basin of an earlier, smaller `D` (docs/dagger.md).
    pub warm_start: bool,
    /// Which network is the run's best.
    pub select: Select,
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
            disturbance: DisturbanceSpec::None,
            label_margin: 0.0,
            falsify_budget: 0,
            counterexamples: 8,
            certify_boxes: 0,
            layer_samples: 0,
            warm_start: true,
            select: Select::Validation,
            seed: 11,
        }
    }
}

fn from_text<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<DisturbanceSpec, D::Error> {
    let text = String::deserialize(d)?;
    text.parse().map_err(serde::de::Error::custom)
}

/// The network and its training (used by `cbfd dagger`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NnConfig {
    /// The network's inputs as expressions of the states (`sin(theta)`); default:
    /// the model's own map (the paper's for the built-in water vehicle, else the state).
    pub features: Option<Vec<String>>,
    pub hidden: Vec<usize>,
    pub activation: Activation,
    pub loss: Loss,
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
    /// Weight of the robust rows in the loss (beyond the paper; 0: imitation alone).
    /// Each sample where some control meets every row also pays
    /// `row_loss * mean_i relu(row_margin - dist_i)`, where `dist_i` is the signed
    /// distance of the network's output to row `i`'s half-space `a_i . u >= b_i`, in
    /// units of the labels' standard deviations.
    pub row_loss: f64,
    /// The distance inside every row the row loss asks for.
    pub row_margin: f64,
    /// The share of each epoch's samples (and of the validation loss) taken from the
    /// states drawn over a certificate's layers, the rest from the episodes' states
    /// (`None`, or a dataset without both parts: drawn as a whole): the episodes carry
    /// the way to the goal, which millions of layer states can outweigh.
    pub layer_share: Option<f64>,
}

impl Default for NnConfig {
    fn default() -> Self {
        NnConfig {
            features: None,
            hidden: vec![32, 32],
            activation: Activation::Relu,
            loss: Loss::Huber,
            epochs: 60,
            batch_size: 256,
            learning_rate: 3e-3,
            weight_decay: 1e-4,
            patience: 8,
            samples_per_epoch: 32768,
            seed: 3,
            row_loss: 0.0,
            row_margin: 0.05,
            layer_share: None,
        }
    }
}

/// How runs on the model are carried out: not part of the model's hash.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSettings {
    /// Episode length in steps (`horizon_s / dt`).
    pub horizon: usize,
    pub seed: u64,
    pub dagger: DaggerConfig,
    pub nn: NnConfig,
    /// `[certify]`: the region `cbfd certify` and `dagger --certify` cover when no
    /// `--region` is given (`None`: `X0` widened to the obstacle field).
    pub certify_region: Option<BoxSet>,
    /// `[ros2]`, as written: the `cbfd-ros2` crate gives it its meaning (and its
    /// errors), so the math holds no ROS.
    pub ros2: Option<toml::Table>,
    /// The names the file's expressions may use, for tables other crates read.
    pub names: ExpressionNames,
}

impl RunSettings {
    /// DAgger's rollout horizon in steps (`dagger.horizon_s`, else the episode's).
    pub fn dagger_horizon(&self, dt: f64) -> usize {
        self.dagger.horizon_s.map_or(self.horizon, |h| steps(h, dt))
    }
}

/// Seconds to steps of `dt`, at least one.
pub fn steps(seconds: f64, dt: f64) -> usize {
    (seconds / dt).round().max(1.0) as usize
}

/// A validated scenario: the model and the run settings.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub model: Arc<Model>,
    pub run: RunSettings,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    dt: f64,
    horizon_s: f64,
    #[serde(default)]
    seed: u64,
    system: SystemSpec,
    disturbance: DisturbanceSetSpec,
    input: Option<BoxSpec>,
    reference: ReferenceSpec,
    goal: Option<GoalSpec>,
    initial: BoxSpec,
    #[serde(rename = "barrier")]
    barriers: Vec<BarrierSpec>,
    map: Option<MapSpec>,
    certify: Option<BoxSpec>,
    #[serde(default)]
    dagger: DaggerConfig,
    #[serde(default)]
    nn: NnConfig,
    ros2: Option<toml::Table>,
}

/// `[map]`: which pairs of states are positions in the plane, for the pictures.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MapSpec {
    positions: Vec<[String; 2]>,
}

/// `[system]`, by its `kind`.
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum SystemSpec {
    Unicycle(UnicycleSpec),
    DoubleIntegrator(NoParameters),
    Expr(ExprSystemSpec),
}

/// `kind = "expr"`: a system written in the file.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExprSystemSpec {
    states: Vec<String>,
    inputs: Vec<String>,
    #[serde(default)]
    params: BTreeMap<String, f64>,
    f: Vec<String>,
    g: Vec<Vec<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct UnicycleSpec {
    speed: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParameters {}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DisturbanceSetSpec {
    matrix: Vec<Vec<f64>>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    rate_bound: Option<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BoxSpec {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

/// `[reference]`, by its `kind`.
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum ReferenceSpec {
    Heading(HeadingSpec),
    Pd(PdSpec),
    Expr(ExprReferenceSpec),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExprReferenceSpec {
    u: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HeadingSpec {
    #[serde(default = "one")]
    gain: f64,
    #[serde(default = "xy")]
    position: Vec<usize>,
    #[serde(default = "two")]
    heading: usize,
    target: Option<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PdSpec {
    #[serde(default = "one")]
    kp: f64,
    #[serde(default = "one")]
    kd: f64,
    #[serde(default = "x")]
    position: Vec<usize>,
    #[serde(default = "one_index")]
    velocity: usize,
    #[serde(default = "origin")]
    target: Vec<f64>,
}

fn one() -> f64 {
    1.0
}
fn xy() -> Vec<usize> {
    vec![0, 1]
}
fn x() -> Vec<usize> {
    vec![0]
}
fn two() -> usize {
    2
}
fn one_index() -> usize {
    1
}
fn origin() -> Vec<f64> {
    vec![0.0]
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GoalSpec {
    states: Vec<usize>,
    center: Vec<f64>,
    radius_sq: f64,
}

/// One `[[barrier]]`, by its `kind`.
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum BarrierSpec {
    Circle(CircleSpec),
    Halfspace(HalfspaceSpec),
    Expr(ExprBarrierSpec),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExprBarrierSpec {
    name: Option<String>,
    h: String,
    relative_degree: usize,
    class_k: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CircleSpec {
    name: Option<String>,
    states: Vec<usize>,
    center: Vec<f64>,
    radius_sq: f64,
    relative_degree: usize,
    class_k: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HalfspaceSpec {
    name: Option<String>,
    normal: Vec<f64>,
    #[serde(default)]
    offset: f64,
    relative_degree: usize,
    class_k: Vec<f64>,
}

/// A section tagged by `kind`: its variants, and how to read each one's fields.
type VariantReader = fn(toml::Value) -> std::result::Result<(), (String, String)>;

fn read_as<T: serde::de::DeserializeOwned>(
    v: toml::Value,
) -> std::result::Result<(), (String, String)> {
    serde_path_to_error::deserialize::<_, T>(v)
        .map(|_| ())
        .map_err(|e| (e.path().to_string(), e.into_inner().to_string()))
}

fn variants(section: &str) -> Option<&'static [(&'static str, VariantReader)]> {
    const SYSTEM: &[(&str, VariantReader)] = &[
        ("unicycle", read_as::<UnicycleSpec>),
        ("double_integrator", read_as::<NoParameters>),
        ("expr", read_as::<ExprSystemSpec>),
    ];
    const REFERENCE: &[(&str, VariantReader)] = &[
        ("heading", read_as::<HeadingSpec>),
        ("pd", read_as::<PdSpec>),
        ("expr", read_as::<ExprReferenceSpec>),
    ];
    const BARRIER: &[(&str, VariantReader)] = &[
        ("circle", read_as::<CircleSpec>),
        ("halfspace", read_as::<HalfspaceSpec>),
        ("expr", read_as::<ExprBarrierSpec>),
    ];
    match section {
        "system" => Some(SYSTEM),
        "reference" => Some(REFERENCE),
        s if s.starts_with("barrier[") => Some(BARRIER),
        _ => None,
    }
}

/// Serde reports an error inside a `kind`-tagged section at the section itself
/// (`barrier[2]`): the tagged enum buffers the section before it picks the variant.
/// This reads the section again as its variant, for the full path of the value
/// (`barrier[2].class_k[1]`) or of the `kind`.
fn refine(text: &str, key: String, message: String) -> Error {
    let fallback = |key: String, message: String| Error::Parse { key, message };
    let Some(table) = variants(&key) else {
        return fallback(key, message);
    };
    let Ok(root) = toml::from_str::<toml::Value>(text) else {
        return fallback(key, message);
    };
    let section = match key.split_once('[') {
        Some((name, index)) => index
            .trim_end_matches(']')
            .parse::<usize>()
            .ok()
            .and_then(|i| root.get(name)?.get(i)),
        None => root.get(&key),
    };
    let Some(toml::Value::Table(fields)) = section else {
        return fallback(key, message);
    };
    let mut fields = fields.clone();
    let names: Vec<&str> = table.iter().map(|(n, _)| *n).collect();
    let kind = match fields.remove("kind") {
        Some(toml::Value::String(k)) => k,
        Some(other) => {
            return fallback(
                format!("{key}.kind"),
                format!("expected one of {names:?}, got {other}"),
            )
        }
        None => return fallback(format!("{key}.kind"), format!("missing (one of {names:?})")),
    };
    let Some((_, read)) = table.iter().find(|(n, _)| *n == kind) else {
        return fallback(
            format!("{key}.kind"),
            format!("unknown kind `{kind}` (one of {names:?})"),
        );
    };
    match read(toml::Value::Table(fields)) {
        Err((inner, message)) if inner != "." => fallback(format!("{key}.{inner}"), message),
        // A missing field is reported at its table: name the field.
        Err((_, message)) => match missing_field(&message) {
            Some(field) => fallback(format!("{key}.{field}"), message),
            None => fallback(key, message),
        },
        Ok(()) => fallback(key, message),
    }
}

/// `radius_sq` of serde's "missing field `radius_sq`".
fn missing_field(message: &str) -> Option<&str> {
    message.strip_prefix("missing field `")?.split('`').next()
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

fn parse_box(key: &str, lower: &[f64], upper: &[f64], dim: usize, what: &str) -> Result<BoxSet> {
    if lower.len() != dim || upper.len() != dim {
        return Err(Error::invalid(
            key,
            format!(
                "lower and upper must have {dim} entries ({what}), got {} and {}",
                lower.len(),
                upper.len()
            ),
        ));
    }
    finite_all(&format!("{key}.lower"), lower)?;
    finite_all(&format!("{key}.upper"), upper)?;
    for i in 0..dim {
        if lower[i] > upper[i] {
            return Err(Error::invalid(
                format!("{key}.lower[{i}]"),
                format!("lower {} > upper {}", lower[i], upper[i]),
            ));
        }
    }
    Ok(BoxSet::new(lower, upper))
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

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
        Self::from_toml(&text)
    }

    /// Parses and validates scenario TOML.
    pub fn from_toml(text: &str) -> Result<Self> {
        let de = toml::Deserializer::parse(text).map_err(|e| Error::Parse {
            key: String::new(),
            message: e.to_string(),
        })?;
        let file: ScenarioFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let key = if key == "." { String::new() } else { key };
            let message = e.into_inner().to_string();
            if variants(&key).is_none() {
                if let Some(field) = missing_field(&message) {
                    let key = if key.is_empty() {
                        field.to_string()
                    } else {
                        format!("{key}.{field}")
                    };
                    return Error::Parse { key, message };
                }
            }
            refine(text, key, message)
        })?;
        Self::from_file_spec(file)
    }

    fn from_file_spec(raw: ScenarioFile) -> Result<Self> {
        let dt = positive("dt", raw.dt)?;
        let horizon_s = positive("horizon_s", raw.horizon_s)?;
        let (system, exprs) = system_of(&raw)?;
        let (n, m) = (system.n(), system.m());
        let goal = goal_of(raw.goal.as_ref(), n)?;
        let initial = parse_box(
            "initial",
            &raw.initial.lower,
            &raw.initial.upper,
            n,
            "one per state",
        )?;
        let x0_samples = samples_of(&initial, n);
        check_system_finite(&system, m, &x0_samples)?;
        let reference = reference_of(&raw.reference, n, m, goal.as_ref(), &exprs, &x0_samples)?;
        let barriers = barriers_of(&raw.barriers, n, &exprs, &x0_samples)?;
        check_geometry(&barriers, &initial, goal.as_ref(), n)?;
        let mut run = run_settings(&raw, horizon_s, dt, system.n())?;
        run.ros2 = raw.ros2.clone();
        run.names = ExpressionNames {
            states: exprs.states.clone(),
            inputs: exprs.inputs.clone(),
            params: exprs.params.clone(),
        };
        let rows_tape = RowsTape::new(&system, &barriers)
            .map_err(|e| Error::invalid("barrier", format!("the robust rows: {e}")))?;
        let mut model = Model {
            name: raw.name,
            system,
            barriers,
            reference,
            goal,
            initial,
            dt,
            hash: 0,
            rows_tape,
            map_positions: Vec::new(),
        };
        model.map_positions = map_positions(raw.map.as_ref(), &model.state_names())?;
        model.hash = model.compute_hash();
        if let Err(e) = crate::nn::FeatureMap::configured(&model, run.nn.features.as_deref()) {
            let (key, message) = match e {
                Error::Argument { what, message } => (format!("nn.{what}"), message),
                other => ("nn.features".to_string(), other.to_string()),
            };
            return Err(Error::invalid(key, message));
        }
        // Relative degree and u-w coupling, at states spread over the region of interest.
        let samples = check_samples(&model);
        for b in &model.barriers {
            b.check(&model.system, &samples)?;
        }
        Ok(Scenario {
            model: Arc::new(model),
            run,
        })
    }
}

/// `[system]`, `[disturbance]` and `[input]`: the control-affine system, and the names
/// its expressions use.
fn system_of(raw: &ScenarioFile) -> Result<(System, ExprNames)> {
    let (dynamics, exprs) = match &raw.system {
        SystemSpec::Unicycle(u) => (
            Dynamics::Unicycle {
                speed: finite("system.speed", u.speed)?,
            },
            ExprNames::builtin(3),
        ),
        SystemSpec::DoubleIntegrator(NoParameters {}) => {
            (Dynamics::DoubleIntegrator, ExprNames::builtin(2))
        }
        SystemSpec::Expr(spec) => expr_system(spec)?,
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
        &d.lower,
        &d.upper,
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
        Some(b) => Some(parse_box("input", &b.lower, &b.upper, m, "one per input")?),
        None => None,
    };
    let mut rate_bound = [0.0; MAX_DISTURBANCES];
    if let Some(r) = &d.rate_bound {
        if r.len() != l {
            return Err(Error::invalid(
                "disturbance.rate_bound",
                format!("must have {l} entries (one per channel), got {}", r.len()),
            ));
        }
        for (k, v) in r.iter().enumerate() {
            if !(v.is_finite() && *v >= 0.0) {
                return Err(Error::invalid(
                    format!("disturbance.rate_bound[{k}]"),
                    format!("must be a finite number >= 0, got {v}"),
                ));
            }
        }
        rate_bound[..l].copy_from_slice(r);
    }
    let system = System {
        dynamics,
        disturbance_matrix,
        w_box,
        u_box,
        rate_bound,
    };
    Ok((system, exprs))
}

/// `[goal]`, checked against the `n` states.
fn goal_of(g: Option<&GoalSpec>, n: usize) -> Result<Option<Goal>> {
    Ok(match g {
        Some(g) => {
            check_states("goal.states", &g.states, n)?;
            if g.center.len() != g.states.len() {
                return Err(Error::invalid(
                    "goal.center",
                    format!("must have {} entries, like goal.states", g.states.len()),
                ));
            }
            finite_all("goal.center", &g.center)?;
            Some(Goal {
                states: g.states.clone(),
                center: g.center.clone(),
                radius_sq: positive("goal.radius_sq", g.radius_sq)?,
            })
        }
        None => None,
    })
}

/// An expression system must be finite at the samples of X0.
fn check_system_finite(system: &System, m: usize, x0_samples: &[Vec<f64>]) -> Result<()> {
    if let Dynamics::Expr(e) = &system.dynamics {
        for (i, p) in e.f.iter().enumerate() {
            finite_on("system.f", &format!("[{i}]"), p, x0_samples)?;
        }
        for (k, p) in e.g.iter().enumerate() {
            finite_on(
                "system.g",
                &format!("[{}][{}]", k / m, k % m),
                p,
                x0_samples,
            )?;
        }
    }
    Ok(())
}

/// `[reference]`: the nominal controller.
fn reference_of(
    spec: &ReferenceSpec,
    n: usize,
    m: usize,
    goal: Option<&Goal>,
    exprs: &ExprNames,
    x0_samples: &[Vec<f64>],
) -> Result<Reference> {
    Ok(match spec {
        ReferenceSpec::Heading(HeadingSpec {
            gain,
            position,
            heading,
            target,
        }) => {
            if position.len() != 2 {
                return Err(Error::invalid("reference.position", "needs two states"));
            }
            check_states("reference.position", position, n)?;
            check_states("reference.heading", &[*heading], n)?;
            let target = match (target, goal) {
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
                gain: positive("reference.gain", *gain)?,
                position: [position[0], position[1]],
                heading: *heading,
                target: [target[0], target[1]],
            }
        }
        ReferenceSpec::Pd(PdSpec {
            kp,
            kd,
            position,
            velocity,
            target,
        }) => {
            check_states("reference.position", position, n)?;
            check_states("reference.velocity", &[*velocity], n)?;
            if target.len() != 1 {
                return Err(Error::invalid("reference.target", "needs one entry"));
            }
            Reference::Pd {
                kp: positive("reference.kp", *kp)?,
                kd: positive("reference.kd", *kd)?,
                position: position[0],
                velocity: *velocity,
                target: finite("reference.target[0]", target[0])?,
            }
        }
        ReferenceSpec::Expr(ExprReferenceSpec { u }) => {
            if u.len() != m {
                return Err(Error::invalid(
                    "reference.u",
                    format!("expected {m} expressions (one per input), got {}", u.len()),
                ));
            }
            let mut programs = Vec::new();
            for (j, text) in u.iter().enumerate() {
                let key = format!("reference.u[{j}]");
                let p = exprs.compile(&key, text, Smoothness::Any)?;
                finite_on("reference.u", &format!("[{j}]"), &p, x0_samples)?;
                programs.push(p);
            }
            Reference::expr(programs).map_err(|e| Error::invalid("reference.u", e.to_string()))?
        }
    })
}

/// The `[[barrier]]`s, each finite at the samples of X0.
fn barriers_of(
    specs: &[BarrierSpec],
    n: usize,
    exprs: &ExprNames,
    x0_samples: &[Vec<f64>],
) -> Result<Vec<Barrier>> {
    if specs.is_empty() {
        return Err(Error::invalid(
            "barrier",
            "at least one [[barrier]] is required",
        ));
    }
    if specs.len() > MAX_BARRIERS {
        return Err(Error::invalid(
            "barrier",
            format!("at most {MAX_BARRIERS} barriers"),
        ));
    }
    let mut barriers = Vec::new();
    for (i, spec) in specs.iter().enumerate() {
        let b = barrier(i, spec, n, exprs)?;
        if let Shape::Expr { program, .. } = &b.shape {
            finite_on(&format!("barrier[{i}].h"), "", program, x0_samples)?;
        }
        barriers.push(b);
    }
    Ok(barriers)
}

/// Geometry: X0 must be safe, and the goal reachable.
fn check_geometry(
    barriers: &[Barrier],
    initial: &BoxSet,
    goal: Option<&Goal>,
    n: usize,
) -> Result<()> {
    for b in barriers {
        let lowest = min_h_over_box(b, initial);
        if lowest < 0.0 {
            return Err(Error::invalid(
                "initial",
                format!(
                    "X0 overlaps the unsafe set of barrier `{}` (min h over X0 = {lowest:.4})",
                    b.name
                ),
            ));
        }
        if let Some(g) = goal {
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
                // Which states an expression reads is not tracked: not checked.
                Shape::Expr { .. } => false,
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
    Ok(())
}

/// The names a scenario's expressions use: its states (`x1`..`xn` for a built-in
/// system), inputs and named constants.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExpressionNames {
    pub states: Vec<String>,
    pub inputs: Vec<String>,
    pub params: BTreeMap<String, f64>,
}

/// What the names in a scenario's expressions mean: the states (`x1`..`xn` for a
/// built-in system), the named constants, and the inputs, which appear in none.
struct ExprNames {
    states: Vec<String>,
    inputs: Vec<String>,
    params: BTreeMap<String, f64>,
}

impl ExprNames {
    fn builtin(n: usize) -> ExprNames {
        ExprNames {
            states: (1..=n).map(|i| format!("x{i}")).collect(),
            inputs: vec!["u".into()],
            params: BTreeMap::new(),
        }
    }

    /// Compiles one expression; an error names `key` and the column.
    fn compile(&self, key: &str, text: &str, smoothness: Smoothness) -> Result<Program> {
        let names = Names {
            variables: &self.states,
            constants: Some(&self.params),
            forbidden: &self.inputs,
        };
        Program::compile(text, &names, smoothness).map_err(|e| Error::invalid(key, e.to_string()))
    }
}

/// Names a user may give: a letter or `_`, then letters, digits, `_`; not a
/// function's or `pi`.
fn check_name(key: &str, name: &str) -> Result<()> {
    const RESERVED: [&str; 13] = [
        "pi", "sin", "cos", "tan", "exp", "ln", "sqrt", "tanh", "atan2", "abs", "min", "max",
        "wrap",
    ];
    let mut chars = name.chars();
    let ok = chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !ok {
        return Err(Error::invalid(
            key,
            format!("\"{name}\" is not a name (a letter or _, then letters, digits or _)"),
        ));
    }
    if RESERVED.contains(&name) {
        return Err(Error::invalid(key, format!("\"{name}\" is reserved")));
    }
    Ok(())
}

/// `[system] kind = "expr"`: the names, then `f` (one per state) and `g` (n rows of
/// m), each differentiable.
fn expr_system(spec: &ExprSystemSpec) -> Result<(Dynamics, ExprNames)> {
    let (n, m) = (spec.states.len(), spec.inputs.len());
    if n == 0 || n > MAX_STATES {
        return Err(Error::invalid(
            "system.states",
            format!("needs 1 to {MAX_STATES} names, got {n}"),
        ));
    }
    if m == 0 || m > MAX_INPUTS {
        return Err(Error::invalid(
            "system.inputs",
            format!("needs 1 to {MAX_INPUTS} names, got {m}"),
        ));
    }
    let mut seen: Vec<&str> = Vec::new();
    for (list, key) in [
        (&spec.states, "system.states"),
        (&spec.inputs, "system.inputs"),
    ] {
        for (i, name) in list.iter().enumerate() {
            check_name(&format!("{key}[{i}]"), name)?;
            if seen.contains(&name.as_str()) {
                return Err(Error::invalid(
                    format!("{key}[{i}]"),
                    format!("\"{name}\" is named twice"),
                ));
            }
            seen.push(name);
        }
    }
    for (name, v) in &spec.params {
        check_name("system.params", name)?;
        if seen.contains(&name.as_str()) {
            return Err(Error::invalid(
                format!("system.params.{name}"),
                "is also a state or an input",
            ));
        }
        finite(&format!("system.params.{name}"), *v)?;
    }
    let names = ExprNames {
        states: spec.states.clone(),
        inputs: spec.inputs.clone(),
        params: spec.params.clone(),
    };
    if spec.f.len() != n {
        return Err(Error::invalid(
            "system.f",
            format!(
                "expected {n} expressions (one per state), got {}",
                spec.f.len()
            ),
        ));
    }
    if spec.g.len() != n || spec.g.iter().any(|row| row.len() != m) {
        return Err(Error::invalid(
            "system.g",
            format!("expected {n} rows of {m}"),
        ));
    }
    let f = spec
        .f
        .iter()
        .enumerate()
        .map(|(i, t)| names.compile(&format!("system.f[{i}]"), t, Smoothness::Differentiable))
        .collect::<Result<Vec<_>>>()?;
    let mut g = Vec::with_capacity(n * m);
    for (i, row) in spec.g.iter().enumerate() {
        for (j, t) in row.iter().enumerate() {
            g.push(names.compile(
                &format!("system.g[{i}][{j}]"),
                t,
                Smoothness::Differentiable,
            )?);
        }
    }
    let dynamics = Dynamics::Expr(
        crate::system::ExprDynamics::new(spec.states.clone(), spec.inputs.clone(), f, g)
            .map_err(|e| Error::invalid("system.f", e.to_string()))?,
    );
    Ok((dynamics, names))
}

/// The map's position pairs by state name; default the first two states.
fn map_positions(spec: Option<&MapSpec>, names: &[String]) -> Result<Vec<[usize; 2]>> {
    let Some(spec) = spec else {
        return Ok(vec![[0, 1.min(names.len() - 1)]]);
    };
    if spec.positions.is_empty() {
        return Err(Error::invalid(
            "map.positions",
            "needs at least one pair of states",
        ));
    }
    let mut pairs = Vec::new();
    for (i, pair) in spec.positions.iter().enumerate() {
        let mut ids = [0; 2];
        for (k, name) in pair.iter().enumerate() {
            ids[k] = names.iter().position(|s| s == name).ok_or_else(|| {
                Error::invalid(
                    format!("map.positions[{i}][{k}]"),
                    format!(
                        "unknown state \"{name}\" (the states: {})",
                        names.join(", ")
                    ),
                )
            })?;
        }
        pairs.push(ids);
    }
    Ok(pairs)
}

/// 64 states drawn in `X0` (a pinned coordinate keeps its value), for the checks.
fn samples_of(initial: &BoxSet, n: usize) -> Vec<Vec<f64>> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x5a3e);
    (0..64)
        .map(|_| {
            (0..n)
                .map(|i| {
                    let (lo, hi) = (initial.lower[i], initial.upper[i]);
                    if lo < hi {
                        rng.random_range(lo..hi)
                    } else {
                        lo
                    }
                })
                .collect()
        })
        .collect()
}

/// Refuses an expression that is NaN or infinite at a sampled state of `X0`, naming
/// the state.
fn finite_on(key: &str, index: &str, p: &Program, samples: &[Vec<f64>]) -> Result<()> {
    for x in samples {
        let v: f64 = p.eval(x);
        if !v.is_finite() {
            return Err(Error::invalid(
                format!("{key}{index}"),
                format!("is {v} at x = {x:?}, a state of X0"),
            ));
        }
    }
    Ok(())
}

/// One `[[barrier]]`, checked; `i` is its index in the file.
fn barrier(i: usize, spec: &BarrierSpec, n: usize, exprs: &ExprNames) -> Result<Barrier> {
    let key = |k: &str| format!("barrier[{i}].{k}");
    let (name, shape, relative_degree, class_k) = match spec {
        BarrierSpec::Circle(CircleSpec {
            name,
            states,
            center,
            radius_sq,
            relative_degree,
            class_k,
        }) => {
            check_states(&key("states"), states, n)?;
            if center.len() != states.len() {
                return Err(Error::invalid(
                    key("center"),
                    format!("must have {} entries, like states", states.len()),
                ));
            }
            finite_all(&key("center"), center)?;
            let radius_sq = finite(&key("radius_sq"), *radius_sq)?;
            if radius_sq < 0.0 {
                return Err(Error::invalid(
                    key("radius_sq"),
                    format!("the squared radius must be >= 0, got {radius_sq}"),
                ));
            }
            let shape = Shape::Circle {
                states: states.clone(),
                center: center.clone(),
                radius_sq,
            };
            (name, shape, *relative_degree, class_k)
        }
        BarrierSpec::Halfspace(HalfspaceSpec {
            name,
            normal,
            offset,
            relative_degree,
            class_k,
        }) => {
            if normal.len() != n {
                return Err(Error::invalid(
                    key("normal"),
                    format!("must have {n} entries"),
                ));
            }
            finite_all(&key("normal"), normal)?;
            let shape = Shape::HalfSpace {
                normal: normal.clone(),
                offset: finite(&key("offset"), *offset)?,
            };
            (name, shape, *relative_degree, class_k)
        }
        BarrierSpec::Expr(ExprBarrierSpec {
            name,
            h,
            relative_degree,
            class_k,
        }) => {
            let program = exprs.compile(&key("h"), h, Smoothness::Differentiable)?;
            let shape =
                Shape::expr(program, n).map_err(|e| Error::invalid(key("h"), e.to_string()))?;
            (name, shape, *relative_degree, class_k)
        }
    };
    if !(1..=2).contains(&relative_degree) {
        return Err(Error::invalid(
            key("relative_degree"),
            format!("must be 1 or 2, got {relative_degree}"),
        ));
    }
    if class_k.len() != relative_degree {
        return Err(Error::invalid(
            key("class_k"),
            format!(
                "needs one gain per order ({relative_degree}), got {}",
                class_k.len()
            ),
        ));
    }
    let mut gains = [0.0; 2];
    for (j, k) in class_k.iter().enumerate() {
        gains[j] = positive(&format!("barrier[{i}].class_k[{j}]"), *k)?;
    }
    Ok(Barrier {
        name: name.clone().unwrap_or(format!("barrier_{}", i + 1)),
        shape,
        relative_degree,
        gains,
    })
}

/// The run settings, checked.
fn run_settings(raw: &ScenarioFile, horizon_s: f64, dt: f64, n: usize) -> Result<RunSettings> {
    let dagger = raw.dagger.clone();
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
    if dagger.layer_samples > 0 && dagger.certify_boxes == 0 {
        return Err(Error::invalid(
            "dagger.layer_samples",
            "needs dagger.certify_boxes > 0 (the states are drawn in the certificate's layers)",
        ));
    }
    if dagger.counterexamples == 0 {
        return Err(Error::invalid("dagger.counterexamples", "must be >= 1"));
    }
    if dagger.subsample == 0 {
        return Err(Error::invalid("dagger.subsample", "must be >= 1"));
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
    let nn = raw.nn.clone();
    if nn.hidden.is_empty() || nn.hidden.contains(&0) {
        return Err(Error::invalid(
            "nn.hidden",
            "needs at least one non-empty layer",
        ));
    }
    positive("nn.learning_rate", nn.learning_rate)?;
    for (key, v) in [
        ("nn.row_loss", nn.row_loss),
        ("nn.row_margin", nn.row_margin),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::invalid(key, "must be finite and >= 0"));
        }
    }
    if let Some(share) = nn.layer_share {
        if !(0.0..=1.0).contains(&share) {
            return Err(Error::invalid("nn.layer_share", "must be within [0, 1]"));
        }
    }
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
    let certify_region = raw
        .certify
        .as_ref()
        .map(|b| parse_box("certify", &b.lower, &b.upper, n, "one per state"))
        .transpose()?;
    Ok(RunSettings {
        horizon: steps(horizon_s, dt),
        seed: raw.seed,
        dagger,
        nn,
        certify_region,
        ros2: None,
        names: ExpressionNames::default(),
    })
}

/// States spread over `X0` and around the circles, where the barrier checks run.
fn check_samples(model: &Model) -> Vec<Vec<f64>> {
    let n = model.system.n();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x5eed);
    let mut lo = model.initial.lower;
    let mut hi = model.initial.upper;
    for b in &model.barriers {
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
        // Not exact for an expression: the smallest `h` at the box's corners and at
        // 4096 states drawn in it.
        Shape::Expr {
            program, margin, ..
        } => {
            let n = bx.dim;
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xb0c5);
            let corners = (0..1usize << n.min(10)).map(|mask| {
                (0..n)
                    .map(|i| {
                        if mask >> i & 1 == 1 {
                            bx.upper[i]
                        } else {
                            bx.lower[i]
                        }
                    })
                    .collect::<Vec<f64>>()
            });
            let draws = (0..4096).map(|_| {
                (0..n)
                    .map(|i| {
                        if bx.lower[i] < bx.upper[i] {
                            rng.random_range(bx.lower[i]..bx.upper[i])
                        } else {
                            bx.lower[i]
                        }
                    })
                    .collect::<Vec<f64>>()
            });
            corners
                .collect::<Vec<_>>()
                .into_iter()
                .chain(draws.collect::<Vec<_>>())
                .map(|x| program.eval::<f64>(&x) - margin)
                .fold(f64::INFINITY, f64::min)
        }
    }
}
