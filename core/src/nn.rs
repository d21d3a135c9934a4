//! The neural-network controller: the paper's feature map, an MLP whose real-time
//! forward pass is hand-written f32 with no allocation, its safetensors file format,
//! and its interval bounds (the policies on it live in [`crate::policy`]).

use crate::error::{Error, Result};
use crate::expr::{Names, Program, Smoothness};
use crate::interval::{sum_enclosure, Interval};
use crate::limits::*;
use crate::model::Model;
use crate::symbolic::Scalar;
use crate::system::Dynamics;
use std::collections::HashMap;

/// Widest hidden layer the stack-allocated forward pass supports.
pub const MAX_WIDTH: usize = 128;
/// The file format tag in the safetensors metadata.
pub const FORMAT: &str = "cbfd-mlp-1";

/// How a state becomes the network's input. The weights file carries it.
#[derive(Clone, Debug, PartialEq)]
pub enum FeatureMap {
    /// The paper's `(x1, x2, sin theta, cos theta)`: removes the jump at +-pi.
    Unicycle,
    /// The state as it is.
    Identity { n: usize },
    /// `nn.features`: expressions of the states (named `states`), one per input.
    Expr {
        states: Vec<String>,
        texts: Vec<String>,
        programs: Vec<Program>,
    },
}

impl FeatureMap {
    /// The default of a model: the paper's map for the built-in water vehicle, else
    /// the state as it is.
    pub fn for_model(model: &Model) -> FeatureMap {
        match model.system.dynamics {
            Dynamics::Unicycle { .. } => FeatureMap::Unicycle,
            _ => FeatureMap::Identity {
                n: model.system.n(),
            },
        }
    }

    /// `nn.features` over the model's states; `None`: the default. An error names the
    /// feature (`features[2]`) and the column.
    pub fn configured(model: &Model, features: Option<&[String]>) -> Result<FeatureMap> {
        let Some(texts) = features else {
            return Ok(FeatureMap::for_model(model));
        };
        FeatureMap::compile(model.state_names(), texts.to_vec())
    }

    fn compile(states: Vec<String>, texts: Vec<String>) -> Result<FeatureMap> {
        if texts.is_empty() || texts.len() > MAX_WIDTH {
            return Err(Error::argument(
                "features",
                format!("needs 1 to {MAX_WIDTH} expressions, got {}", texts.len()),
            ));
        }
        let names = Names {
            variables: &states,
            constants: None,
            forbidden: &[],
        };
        let mut programs = Vec::new();
        for (i, t) in texts.iter().enumerate() {
            if t.contains(['|', ';']) {
                return Err(Error::argument(
                    format!("features[{i}]"),
                    "may not contain `|` or `;`",
                ));
            }
            programs.push(
                Program::compile(t, &names, Smoothness::Any)
                    .map_err(|e| Error::argument(format!("features[{i}]"), e.to_string()))?,
            );
        }
        Ok(FeatureMap::Expr {
            states,
            texts,
            programs,
        })
    }

    pub fn dim(&self) -> usize {
        match self {
            FeatureMap::Unicycle => 4,
            FeatureMap::Identity { n } => *n,
            FeatureMap::Expr { programs, .. } => programs.len(),
        }
    }

    /// The map as the weights file stores it (read back by [`FeatureMap::parse`]).
    pub fn name(&self) -> String {
        match self {
            FeatureMap::Unicycle => "unicycle".into(),
            FeatureMap::Identity { n } => format!("identity{n}"),
            FeatureMap::Expr { states, texts, .. } => {
                format!("expr|{}|{}", states.join(","), texts.join(";"))
            }
        }
    }

    fn parse(s: &str) -> Option<FeatureMap> {
        if s == "unicycle" {
            return Some(FeatureMap::Unicycle);
        }
        if let Some(rest) = s.strip_prefix("expr|") {
            let (states, texts) = rest.split_once('|')?;
            let states: Vec<String> = states.split(',').map(String::from).collect();
            let texts: Vec<String> = texts.split(';').map(String::from).collect();
            if states.len() > MAX_STATES {
                return None;
            }
            return FeatureMap::compile(states, texts).ok();
        }
        match s.strip_prefix("identity")?.parse().ok()? {
            n if n <= MAX_STATES => Some(FeatureMap::Identity { n }),
            _ => None,
        }
    }

    /// Whether the map reads this model's states.
    fn fits(&self, model: &Model) -> bool {
        match self {
            FeatureMap::Unicycle => matches!(model.system.dynamics, Dynamics::Unicycle { .. }),
            FeatureMap::Identity { n } => *n == model.system.n(),
            FeatureMap::Expr { states, .. } => *states == model.state_names(),
        }
    }

    pub fn apply(&self, x: &[f64], out: &mut [f32]) {
        match self {
            FeatureMap::Unicycle => {
                let (s, c) = crate::math::sin_cos(x[2]);
                out[0] = x[0] as f32;
                out[1] = x[1] as f32;
                out[2] = s as f32;
                out[3] = c as f32;
            }
            FeatureMap::Identity { n } => {
                for i in 0..*n {
                    out[i] = x[i] as f32;
                }
            }
            FeatureMap::Expr { programs, .. } => {
                for (o, p) in out.iter_mut().zip(programs) {
                    *o = p.eval(x) as f32;
                }
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

impl Activation {
    pub fn parse(s: &str) -> Result<Activation> {
        match s {
            "relu" => Ok(Activation::Relu),
            "tanh" => Ok(Activation::Tanh),
            _ => Err(Error::argument(
                "activation",
                format!("unknown `{s}` (relu, tanh)"),
            )),
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
        }
    }
}

/// One dense layer, `y = W x + b`, `W` row-major `out x inp` (as in the file).
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    pub inp: usize,
    pub out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    /// `W` transposed (`inp x out`): the inference kernel walks it column by column,
    /// so the inner loop runs over outputs with no reduction and vectorizes.
    wt: Vec<f32>,
}

impl Layer {
    pub fn new(inp: usize, out: usize, w: Vec<f32>, b: Vec<f32>) -> Layer {
        let mut wt = vec![0.0; w.len()];
        if w.len() == inp * out {
            for o in 0..out {
                for i in 0..inp {
                    wt[i * out + o] = w[o * inp + i];
                }
            }
        }
        Layer { inp, out, w, b, wt }
    }
}

/// A trained network and everything needed to run it.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub features: FeatureMap,
    pub activation: Activation,
    /// Input standardization: `(phi(x) - mean) / std`.
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    /// Output de-standardization: `u = y * std + mean`.
    pub out_mean: Vec<f32>,
    pub out_std: Vec<f32>,
    pub layers: Vec<Layer>,
    /// Saturation when the scenario bounds `u`.
    pub u_lower: Option<Vec<f32>>,
    pub u_upper: Option<Vec<f32>>,
    /// Provenance: scenario, DAgger iteration, validation metrics (JSON).
    pub scenario_name: String,
    pub scenario_hash: u64,
    pub iteration: usize,
    pub metrics: String,
}

impl Mlp {
    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }
    pub fn hidden(&self) -> Vec<usize> {
        self.layers[..self.layers.len() - 1]
            .iter()
            .map(|l| l.out)
            .collect()
    }
    /// Multiply-adds per forward pass.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.inp * l.out).sum()
    }

    /// The real-time forward pass: f32, stack buffers, no allocation; 8-lane AVX2
    /// when the CPU has it (checked once), portable code otherwise. Every path rounds
    /// the same operations in the same order (a product, then a sum: no fused
    /// multiply-add, which Rust never forms on its own), so the bits are the same on
    /// every CPU ([`KERNEL`]).
    #[inline]
    pub fn forward(&self, x: &[f64], u: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx2() {
                // SAFETY: the CPU supports AVX2 (checked above).
                unsafe { self.forward_avx2(x, u) };
                return;
            }
        }
        self.forward_impl(x, u)
    }

    /// [`Mlp::forward`] on the portable path, whatever the CPU: what a CPU without
    /// AVX2 (or not x86-64) computes. The kernel test compares the two bit for bit.
    pub fn forward_portable(&self, x: &[f64], u: &mut [f64]) {
        self.forward_impl(x, u)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_avx2(&self, x: &[f64], u: &mut [f64]) {
        self.forward_impl(x, u)
    }

    #[inline(always)]
    fn forward_impl(&self, x: &[f64], u: &mut [f64]) {
        let mut a = [0.0f32; MAX_WIDTH];
        let mut b = [0.0f32; MAX_WIDTH];
        let d = self.features.dim();
        self.features.apply(x, &mut a[..d]);
        for i in 0..d {
            a[i] = (a[i] - self.in_mean[i]) / self.in_std[i];
        }
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let (src, dst) = if k.is_multiple_of(2) {
                (&a, &mut b)
            } else {
                (&b, &mut a)
            };
            dense(layer, &src[..layer.inp], &mut dst[..layer.out]);
            if k != last {
                activate(self.activation, &mut dst[..layer.out]);
            }
        }
        let out = if last.is_multiple_of(2) { &b } else { &a };
        for j in 0..self.outputs() {
            let mut v = out[j] * self.out_std[j] + self.out_mean[j];
            if let (Some(lo), Some(hi)) = (&self.u_lower, &self.u_upper) {
                v = v.clamp(lo[j], hi[j]);
            }
            u[j] = v as f64;
        }
    }

    /// Checks shapes and values (used after loading and after training).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Error::argument("weights", m);
        if self.layers.is_empty() {
            return Err(bad("no layers".into()));
        }
        let d = self.features.dim();
        if self.in_mean.len() != d || self.in_std.len() != d {
            return Err(bad(format!("input normalization must have {d} entries")));
        }
        let mut inp = d;
        for (i, l) in self.layers.iter().enumerate() {
            if l.inp != inp || l.w.len() != l.inp * l.out || l.b.len() != l.out {
                return Err(bad(format!("layer {i} has inconsistent shapes")));
            }
            if l.out > MAX_WIDTH || l.out == 0 {
                return Err(bad(format!(
                    "layer {i} width {} outside 1..={MAX_WIDTH}",
                    l.out
                )));
            }
            inp = l.out;
        }
        let m = self.outputs();
        if self.out_mean.len() != m || self.out_std.len() != m {
            return Err(bad(format!("output normalization must have {m} entries")));
        }
        let all = self
            .layers
            .iter()
            .flat_map(|l| l.w.iter().chain(&l.b))
            .chain(&self.in_mean)
            .chain(&self.in_std)
            .chain(&self.out_mean)
            .chain(&self.out_std);
        if all.clone().any(|v| !v.is_finite()) {
            return Err(bad("non-finite parameters".into()));
        }
        if self.in_std.iter().chain(&self.out_std).any(|s| *s <= 0.0) {
            return Err(bad("normalization scales must be > 0".into()));
        }
        Ok(())
    }

    /// A network for `model` of the given layers on `features`, with no normalization
    /// (means 0, scales 1), saturated to `U`, and the model's provenance: what tests and
    /// hand-written controllers build.
    pub fn for_model(
        model: &Model,
        features: FeatureMap,
        activation: Activation,
        layers: Vec<Layer>,
    ) -> Mlp {
        let (d, m) = (features.dim(), model.system.m());
        Mlp {
            features,
            activation,
            in_mean: vec![0.0; d],
            in_std: vec![1.0; d],
            out_mean: vec![0.0; m],
            out_std: vec![1.0; m],
            layers,
            u_lower: None,
            u_upper: None,
            scenario_name: model.name.clone(),
            scenario_hash: model.hash,
            iteration: 0,
            metrics: String::new(),
        }
        .saturated_to(model)
    }

    /// The network saturated to `model`'s `U` when it has one (unsaturated otherwise).
    /// Its `f32` bounds are `U`'s rounded inward, so the kernel's output stays in `U`
    /// (`0.3 as f32` is above `0.3`).
    pub fn saturated_to(mut self, model: &Model) -> Mlp {
        let m = model.system.m();
        let lower = |v: &[f64]| v[..m].iter().map(|&v| f32_at_least(v)).collect();
        let upper = |v: &[f64]| v[..m].iter().map(|&v| -f32_at_least(-v)).collect();
        (self.u_lower, self.u_upper) = match &model.system.u_box {
            Some(b) => (Some(lower(b.lower())), Some(upper(b.upper()))),
            None => (None, None),
        };
        self
    }

    /// Refuses a network trained for another model or of another shape.
    pub fn check_against(&self, sc: &Model) -> Result<()> {
        if self.scenario_hash != sc.hash {
            return Err(Error::argument(
                "weights",
                format!(
                    "trained for scenario `{}` ({:016x}), not this `{}` ({:016x})",
                    self.scenario_name, self.scenario_hash, sc.name, sc.hash
                ),
            ));
        }
        if !self.features.fits(sc) || self.outputs() != sc.system.m() {
            return Err(Error::argument(
                "weights",
                "architecture does not fit this system",
            ));
        }
        Ok(())
    }

    /// FNV-1a of everything the deployed kernel's answer depends on (features,
    /// activation, parameters, normalization, saturation), and nothing else: what a
    /// certificate is bound to.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h ^= *b as u64;
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        eat(self.features.name().as_bytes());
        eat(self.activation.name().as_bytes());
        let none: &[f32] = &[];
        let bounds = [&self.u_lower, &self.u_upper].map(|b| b.as_deref().unwrap_or(none));
        let slices = self
            .layers
            .iter()
            .flat_map(|l| [&l.w[..], &l.b[..]])
            .chain([
                &self.in_mean[..],
                &self.in_std[..],
                &self.out_mean[..],
                &self.out_std[..],
            ])
            .chain(bounds);
        for v in slices {
            eat(&(v.len() as u64).to_le_bytes());
            for x in v {
                eat(&x.to_bits().to_le_bytes());
            }
        }
        h
    }

    /// The safetensors bytes, metadata included.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        use safetensors::tensor::{Dtype, TensorView};
        let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        for (i, l) in self.layers.iter().enumerate() {
            named.push((format!("layer{i}.weight"), vec![l.out, l.inp], bytes(&l.w)));
            named.push((format!("layer{i}.bias"), vec![l.out], bytes(&l.b)));
        }
        named.push((
            "input.mean".into(),
            vec![self.in_mean.len()],
            bytes(&self.in_mean),
        ));
        named.push((
            "input.std".into(),
            vec![self.in_std.len()],
            bytes(&self.in_std),
        ));
        named.push((
            "output.mean".into(),
            vec![self.out_mean.len()],
            bytes(&self.out_mean),
        ));
        named.push((
            "output.std".into(),
            vec![self.out_std.len()],
            bytes(&self.out_std),
        ));
        if let (Some(lo), Some(hi)) = (&self.u_lower, &self.u_upper) {
            named.push(("output.lower".into(), vec![lo.len()], bytes(lo)));
            named.push(("output.upper".into(), vec![hi.len()], bytes(hi)));
        }
        let views: Vec<(String, TensorView)> = named
            .iter()
            .map(|(n, s, b)| {
                TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| Error::argument("weights", e.to_string()))
            })
            .collect::<Result<_>>()?;
        let mut meta = HashMap::new();
        meta.insert("format".into(), FORMAT.into());
        meta.insert("features".into(), self.features.name());
        meta.insert("activation".into(), self.activation.name().into());
        meta.insert(
            "hidden".into(),
            self.hidden()
                .iter()
                .map(|h| h.to_string())
                .collect::<Vec<_>>()
                .join(","),
        );
        meta.insert("outputs".into(), self.outputs().to_string());
        meta.insert("scenario".into(), self.scenario_name.clone());
        meta.insert(
            "scenario_hash".into(),
            format!("{:016x}", self.scenario_hash),
        );
        meta.insert("dagger_iteration".into(), self.iteration.to_string());
        meta.insert("metrics".into(), self.metrics.clone());
        safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::argument("weights", e.to_string()))
    }

    /// Parses and validates safetensors bytes written by [`Mlp::to_safetensors`].
    pub fn from_safetensors(bytes: &[u8]) -> Result<Mlp> {
        let bad = |m: String| Error::argument("weights", m);
        let (st, meta) = open_tagged(bytes, "weights", FORMAT)?;
        let get = |k: &str| {
            meta.get(k)
                .cloned()
                .ok_or_else(|| bad(format!("metadata `{k}` missing")))
        };
        let features = {
            let s = get("features")?;
            FeatureMap::parse(&s).ok_or_else(|| bad(format!("unknown feature map `{s}`")))?
        };
        let tensor = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("tensor `{name}` missing")))?;
            if t.dtype() != safetensors::Dtype::F32 || t.shape() != shape {
                return Err(bad(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.shape()
                )));
            }
            Ok(f32_values(&t))
        };
        let hidden: Vec<usize> = get("hidden")?
            .split(',')
            .map(|h| {
                h.trim()
                    .parse()
                    .map_err(|_| bad(format!("bad hidden `{h}`")))
            })
            .collect::<Result<_>>()?;
        let outputs: usize = get("outputs")?
            .parse()
            .map_err(|_| bad("bad outputs".into()))?;
        let mut widths = vec![features.dim()];
        widths.extend(&hidden);
        widths.push(outputs);
        if widths.iter().any(|w| *w == 0 || *w > MAX_WIDTH) {
            return Err(bad(format!(
                "layer widths {widths:?} outside 1..={MAX_WIDTH}"
            )));
        }
        let mut layers = Vec::new();
        for i in 0..widths.len() - 1 {
            let (inp, out) = (widths[i], widths[i + 1]);
            layers.push(Layer::new(
                inp,
                out,
                tensor(&format!("layer{i}.weight"), &[out, inp])?,
                tensor(&format!("layer{i}.bias"), &[out])?,
            ));
        }
        let d = features.dim();
        let (u_lower, u_upper) = match (st.tensor("output.lower"), st.tensor("output.upper")) {
            (Ok(_), Ok(_)) => (
                Some(tensor("output.lower", &[outputs])?),
                Some(tensor("output.upper", &[outputs])?),
            ),
            _ => (None, None),
        };
        let mlp = Mlp {
            features,
            activation: Activation::parse(&get("activation")?)?,
            in_mean: tensor("input.mean", &[d])?,
            in_std: tensor("input.std", &[d])?,
            out_mean: tensor("output.mean", &[outputs])?,
            out_std: tensor("output.std", &[outputs])?,
            layers,
            u_lower,
            u_upper,
            scenario_name: get("scenario")?,
            scenario_hash: u64::from_str_radix(&get("scenario_hash")?, 16)
                .map_err(|_| bad("bad scenario_hash".into()))?,
            iteration: get("dagger_iteration")?.parse().unwrap_or(0),
            metrics: meta.get("metrics").cloned().unwrap_or_default(),
        };
        mlp.validate()?;
        Ok(mlp)
    }
}

/// The network kernel's name, the same on every CPU: f32, each multiply-add rounded
/// twice (`acc + w * x`), inputs summed in order (`bench.json` names it). Being one,
/// shards and certificates made on different CPUs need not record it to be mixed.
pub const KERNEL: &str = "f32-mul-add-in-order";

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2"))
}

/// Whether [`Mlp::forward`] runs its 8-lane AVX2 path here (the bits are the same
/// either way).
pub fn simd_lanes() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        return "avx2";
    }
    "portable"
}

/// `y = b + sum_i x_i W[:, i]` over the transposed weights, in input order. Outputs
/// go in blocks whose accumulators stay in registers for the whole input loop: 32 at
/// a time (four independent chains hide the add latency), then 8, then one by one.
#[inline(always)]
fn dense(l: &Layer, x: &[f32], y: &mut [f32]) {
    let mut c = 0;
    c = dense_block::<32>(l, x, y, c);
    c = dense_block::<8>(l, x, y, c);
    dense_block::<1>(l, x, y, c);
}

/// Computes outputs `start..` in blocks of `B` while a whole block fits; returns
/// the first output not computed.
#[inline(always)]
fn dense_block<const B: usize>(l: &Layer, x: &[f32], y: &mut [f32], start: usize) -> usize {
    let out = l.out;
    let mut c = start;
    while c + B <= out {
        let mut acc = [0.0f32; B];
        acc.copy_from_slice(&l.b[c..c + B]);
        for (i, xi) in x.iter().enumerate() {
            let w = &l.wt[i * out + c..i * out + c + B];
            for k in 0..B {
                acc[k] += w[k] * xi;
            }
        }
        y[c..c + B].copy_from_slice(&acc);
        c += B;
    }
    c
}

#[inline]
fn activate(a: Activation, v: &mut [f32]) {
    match a {
        Activation::Relu => v.iter_mut().for_each(|x| *x = x.max(0.0)),
        Activation::Tanh => v.iter_mut().for_each(|x| *x = crate::math::tanhf(*x)),
    }
}

/// Unit roundoff of `f32`.
const F32_U: f64 = 1.0 / 16_777_216.0;

/// `gamma_k = k u / (1 - k u)`: the relative bound on a sum of `k` rounded `f32` terms
/// (Higham, *Accuracy and Stability of Numerical Algorithms*, 2002, eq. 3.4), any order
/// and with or without fused multiply-adds.
fn gamma(k: usize) -> f64 {
    let ku = k as f64 * F32_U;
    ku / (1.0 - ku)
}

/// Half the smallest `f32` subnormal, `2^-150`: the absolute error a product or
/// quotient can add when its result underflows (`fl(x y) = x y (1 + d) + e`,
/// `|e| <= 2^-150`; sums and differences that underflow are exact).
const F32_UNDERFLOW: f64 = f32::from_bits(1) as f64 / 2.0;

/// `v` widened by `rel` of its magnitude and two of the smallest `f32` subnormals: what
/// one or a few `f32` roundings (or a 2-ulp `tanhf`) of a value in `v` can add.
fn widen_f32(v: Interval, rel: f64) -> Interval {
    v.widen(rel * v.mag() + 2.0 * f32::from_bits(1) as f64)
}

/// Interval bounds of the features over a box (see [`Mlp::output_bounds`]).
pub struct FeatureBounds {
    tapes: Vec<crate::symbolic::Tape>,
    /// Per expression feature, its gradient over the states; `None` when a feature
    /// has no derivative everywhere (`abs`, `min`, `max`, `wrap`).
    gradients: Option<Vec<crate::symbolic::Tape>>,
}

impl FeatureMap {
    /// What bounding the features over a box needs, built once: the expression
    /// features as tapes (any smooth or not function evaluates over intervals).
    pub fn bounds(&self) -> Result<FeatureBounds> {
        let mut tapes = Vec::new();
        let mut gradients = Some(Vec::new());
        if let FeatureMap::Expr {
            programs, states, ..
        } = self
        {
            for p in programs {
                let mut g = crate::symbolic::Graph::new();
                let id = g.add_program(p);
                tapes.push(
                    g.tape(&[id])
                        .map_err(|e| Error::argument("features", e.to_string()))?,
                );
                let grad: std::result::Result<Vec<_>, _> =
                    (0..states.len()).map(|i| g.derivative(id, i)).collect();
                let tape = grad.and_then(|d| g.tape(&d)).ok();
                gradients = gradients.zip(tape).map(|(mut all, t)| {
                    all.push(t);
                    all
                });
            }
        }
        Ok(FeatureBounds { tapes, gradients })
    }

    /// The Jacobian of the features (exact arithmetic) over the box `x`: `d` rows of
    /// `n`; `None` when a feature has no derivative everywhere.
    fn jacobian(&self, b: &FeatureBounds, x: &[Interval]) -> Option<Vec<Vec<Interval>>> {
        use crate::expr::Func1;
        let n = x.len();
        let zero = Interval::point(0.0);
        let unit = |i: usize| {
            let mut row = vec![zero; n];
            row[i] = Interval::point(1.0);
            row
        };
        Some(match self {
            FeatureMap::Unicycle => {
                let (mut s, mut c) = (vec![zero; n], vec![zero; n]);
                s[2] = x[2].call1(Func1::Cos);
                c[2] = x[2].call1(Func1::Sin).neg();
                vec![unit(0), unit(1), s, c]
            }
            FeatureMap::Identity { n } => (0..*n).map(unit).collect(),
            FeatureMap::Expr { .. } => {
                let tapes = b.gradients.as_ref()?;
                tapes
                    .iter()
                    .map(|t| {
                        let mut row = vec![zero; n];
                        t.eval(x, &mut row);
                        row
                    })
                    .collect()
            }
        })
    }

    /// Contains the `f32` features the kernel computes at every state of the box `x`.
    pub fn enclose(&self, b: &FeatureBounds, x: &[Interval], out: &mut [Interval]) {
        use crate::expr::Func1;
        match self {
            FeatureMap::Unicycle => {
                out[0] = x[0];
                out[1] = x[1];
                out[2] = x[2].call1(Func1::Sin);
                out[3] = x[2].call1(Func1::Cos);
            }
            FeatureMap::Identity { n } => out[..*n].copy_from_slice(&x[..*n]),
            FeatureMap::Expr { .. } => {
                for (o, t) in out.iter_mut().zip(&b.tapes) {
                    let mut v = [Interval::point(0.0)];
                    t.eval(x, &mut v);
                    *o = v[0];
                }
            }
        }
        // The kernel rounds each feature to f32.
        for o in out.iter_mut().take(self.dim()) {
            *o = widen_f32(*o, F32_U);
        }
    }
}

impl Mlp {
    /// Contains the control the deployed `f32` kernel ([`Mlp::forward`]) computes at
    /// every state of the box `x`: interval bound propagation through the layers in
    /// `f64` with outward rounding, each `f32` operation's rounding covered by a bound
    /// derived for it (the features and the normalization: a few units of roundoff;
    /// each dense layer: `gamma_{inp + 1} (|b_j| + sum_i |w_ji| |a_i|)`; `tanh`: 4
    /// units), not assumed away.
    pub fn output_bounds(&self, fb: &FeatureBounds, x: &[Interval], u: &mut [Interval]) {
        self.output_relaxation(fb, x, u);
    }

    /// [`Mlp::output_bounds`], keeping what a joint bound of a linear form of the
    /// outputs needs ([`Mlp::linear_form_lower`]): `None` for tanh networks, which are
    /// bounded by interval propagation alone.
    pub fn output_relaxation(
        &self,
        fb: &FeatureBounds,
        x: &[Interval],
        u: &mut [Interval],
    ) -> Option<OutputRelaxation> {
        let d = self.features.dim();
        let mut a = vec![Interval::point(0.0); d];
        self.features.enclose(fb, x, &mut a);
        for i in 0..d {
            let v = a[i]
                .sub(Interval::point(self.in_mean[i] as f64))
                .div(Interval::point(self.in_std[i] as f64));
            a[i] = widen_f32(v, 3.0 * F32_U);
        }
        let input = a.clone();
        // Interval bound propagation; each layer's pre-activations (rounding included)
        // and rounding bounds are kept for the linear relaxation below.
        let last = self.layers.len() - 1;
        let (mut pre, mut rounding) = (Vec::new(), Vec::new());
        for (k, layer) in self.layers.iter().enumerate() {
            let (mut z, mut eps) = (Vec::with_capacity(layer.out), Vec::with_capacity(layer.out));
            // Midpoint-radius sums over the inputs, column by column of `W` (the inner
            // loop runs over the outputs, with no reduction, and vectorizes).
            let mut mid: Vec<f64> = layer.b.iter().map(|b| *b as f64).collect();
            let mut rad = vec![0.0; layer.out];
            let mut mag: Vec<f64> = mid.iter().map(|b| b.abs()).collect();
            for (i, ai) in a.iter().enumerate() {
                let (m, r) = ai.mid_rad();
                let am = m.abs();
                let column = &layer.wt[i * layer.out..(i + 1) * layer.out];
                for (((md, rd), mg), w) in mid.iter_mut().zip(&mut rad).zip(&mut mag).zip(column) {
                    let (w, aw) = (*w as f64, w.abs() as f64);
                    *md += w * m;
                    *rd += aw * r;
                    *mg += aw * am;
                }
            }
            for j in 0..layer.out {
                // `|b| + sum |w_i| mag(a_i)`, as `mag(a_i) <= |m_i| + r_i`.
                let (y, magnitude) = match sum_enclosure(mid[j], rad[j], mag[j], layer.inp + 1) {
                    Some(y) => (y, mag[j] + rad[j]),
                    None => {
                        let bj = layer.b[j] as f64;
                        let row = &layer.w[j * layer.inp..(j + 1) * layer.inp];
                        row.iter().zip(&a).fold(
                            (Interval::point(bj), bj.abs()),
                            |(y, magnitude), (w, ai)| {
                                let w = *w as f64;
                                (y.add(ai.scale(w)), magnitude + w.abs() * ai.mag())
                            },
                        )
                    }
                };
                // Each of the `inp` rounded products may also underflow, and the
                // sums carry that error on (the bound holds with a fused multiply-add
                // too, whose product is exact).
                let e = gamma(layer.inp + 1) * magnitude * (1.0 + 4.0 * F32_U)
                    + (layer.inp + 1) as f64 * F32_UNDERFLOW * (1.0 + 4.0 * F32_U);
                z.push(y.widen(e));
                eps.push(e);
            }
            a = if k == last {
                z.clone()
            } else {
                z.iter()
                    .map(|y| match self.activation {
                        Activation::Relu => relu_interval(y),
                        Activation::Tanh => {
                            widen_f32(y.call1(crate::expr::Func1::Tanh), 4.0 * F32_U)
                        }
                    })
                    .collect()
            };
            pre.push(z);
            rounding.push(eps);
        }
        if self.activation == Activation::Relu {
            let unit = |j: usize, sign: f64| {
                let mut lambda = vec![Interval::point(0.0); self.outputs()];
                lambda[j] = Interval::point(sign);
                lambda
            };
            for (j, aj) in a.iter_mut().enumerate() {
                let lower = self.linear_bound(unit(j, 1.0), &input, &pre, &rounding);
                let upper = -self.linear_bound(unit(j, -1.0), &input, &pre, &rounding);
                let tight = Interval::new(aj.lo.max(lower), aj.hi.min(upper));
                // A NaN stays NaN: `f64::max` would drop it.
                if !aj.is_nan() && tight.lo <= tight.hi {
                    *aj = tight;
                }
            }
        }
        let mut errors = Vec::with_capacity(self.outputs());
        for j in 0..self.outputs() {
            // The kernel computes `fl(fl(o s) + m)`. With `p = fl(o s) = o s (1 + d1) + e1`
            // and `fl(p + m) = (p + m)(1 + d2)`, its distance from `v = o s + m` is
            // `|o s d1 + e1 + d2 (v + o s d1 + e1)| <= u (1 + u) |o s| + u |v| + (1 + u) e1`:
            // under cancellation (`|v|` far below `|o s|`) the first term is the one
            // that counts.
            let scaled = a[j].mul(Interval::point(self.out_std[j] as f64));
            let exact = scaled.add(Interval::point(self.out_mean[j] as f64));
            let error = (F32_U * (1.0 + F32_U) * scaled.mag()
                + F32_U * exact.mag()
                + (1.0 + F32_U) * F32_UNDERFLOW)
                * (1.0 + 4.0 * F32_U);
            let mut v = exact.widen(error);
            // Linear in the last layer's output where the saturation is idle all over
            // the box.
            let mut linear = !v.is_nan();
            if let (Some(lo), Some(hi)) = (&self.u_lower, &self.u_upper) {
                linear &= lo[j] as f64 <= v.lo && v.hi <= hi[j] as f64;
                v = v.clamp(lo[j] as f64, hi[j] as f64);
            }
            u[j] = v;
            errors.push(linear.then_some(error));
        }
        (self.activation == Activation::Relu).then_some(OutputRelaxation {
            input,
            pre,
            rounding,
            errors,
        })
    }

    /// A lower bound over the box of `sum_j c_j u_j(x)`, the deployed kernel's
    /// control `u` weighted by `c_j` (any value in its interval at each state), from
    /// one backward pass of the linear relaxation through the layers for all outputs
    /// at once: the outputs' shared neurons are counted once, where the sum of
    /// per-output bounds takes each output at its own worst. An output whose
    /// saturation may act in the box enters by its interval `u_j`. NaN when a bound
    /// is NaN.
    pub fn linear_form_lower(&self, r: &OutputRelaxation, c: &[Interval], u: &[Interval]) -> f64 {
        let m = self.outputs();
        let mut lambda = vec![Interval::point(0.0); m];
        let mut rest = Interval::point(0.0);
        for j in 0..m {
            match r.errors[j] {
                // `u_j = s_j o_j + mean_j + e_j`, `|e_j| <= error`.
                Some(error) => {
                    lambda[j] = c[j].scale(self.out_std[j] as f64);
                    rest = rest
                        .add(c[j].scale(self.out_mean[j] as f64))
                        .sub(Interval::point(c[j].mag()).scale(error));
                }
                None => rest = rest.add(c[j].mul(u[j])),
            }
        }
        let joint = self.linear_bound(lambda, &r.input, &r.pre, &r.rounding);
        Interval::point(joint).add(rest).lo
    }

    /// Bounds of `|d u_j / d x_i|` over the box `x`, the largest over the outputs `j`,
    /// one per state `i`: the network's Lipschitz constant along each state, in exact
    /// arithmetic and before the saturation to `U` (which only lowers it). The
    /// Jacobian is propagated forward in intervals: the features', the normalization,
    /// and per layer `W J` times the activation's derivative over the layer's
    /// pre-activation interval (ReLU: `0`, `1` or `[0, 1]`; tanh: `1 - tanh^2`).
    /// `None` when a feature has no derivative everywhere.
    pub fn gradient_bounds(&self, fb: &FeatureBounds, x: &[Interval]) -> Option<Vec<f64>> {
        let n = x.len();
        let d = self.features.dim();
        let mut jac = self.features.jacobian(fb, x)?;
        let mut a = vec![Interval::point(0.0); d];
        self.features.enclose(fb, x, &mut a);
        for i in 0..d {
            let s = Interval::point(self.in_std[i] as f64);
            a[i] = a[i].sub(Interval::point(self.in_mean[i] as f64)).div(s);
            jac[i].iter_mut().for_each(|v| *v = v.div(s));
        }
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let mut z = Vec::with_capacity(layer.out);
            let mut next = Vec::with_capacity(layer.out);
            for o in 0..layer.out {
                let mut y = Interval::point(layer.b[o] as f64);
                let mut row = vec![Interval::point(0.0); n];
                for i in 0..layer.inp {
                    let w = Interval::point(layer.w[o * layer.inp + i] as f64);
                    y = y.add(w.mul(a[i]));
                    for (r, j) in row.iter_mut().zip(&jac[i]) {
                        *r = r.add(w.mul(*j));
                    }
                }
                z.push(y);
                next.push(row);
            }
            if k != last {
                for o in 0..z.len() {
                    let y = &z[o];
                    let slope = match self.activation {
                        Activation::Relu if y.lo > 0.0 => Interval::point(1.0),
                        Activation::Relu if y.hi < 0.0 => Interval::point(0.0),
                        Activation::Relu => Interval::new(0.0, 1.0),
                        Activation::Tanh => {
                            let t = y.call1(crate::expr::Func1::Tanh).abs();
                            Interval::point(1.0)
                                .sub(t.mul(t))
                                .max(&Interval::point(0.0))
                        }
                    };
                    next[o].iter_mut().for_each(|v| *v = v.mul(slope));
                    z[o] = activate_interval(self.activation, &z[o]);
                }
            }
            a = z;
            jac = next;
        }
        Some(
            (0..n)
                .map(|i| {
                    (0..self.outputs())
                        .map(|j| jac[j][i].mul(Interval::point(self.out_std[j] as f64)).mag())
                        .fold(0.0, f64::max)
                })
                .collect(),
        )
    }

    /// A lower bound of `sign * y_j` (`y` the last layer's output) over the input box,
    /// by a linear relaxation of every ReLU propagated backward from the output
    /// (CROWN: Zhang et al., NeurIPS 2018): an unstable neuron `l < z < u` is bounded
    /// above by `u (z - l) / (u - l)` and below by `z` or `0` (the larger side), each
    /// side taken by the sign of its coefficient. Every product and sum is an interval
    /// (outward rounded), each layer's `f32` rounding enters as `|lambda| eps`, and a
    /// coefficient whose sign rounding leaves open takes the neuron's interval instead.
    fn linear_bound(
        &self,
        mut lambda: Vec<Interval>,
        input: &[Interval],
        pre: &[Vec<Interval>],
        rounding: &[Vec<f64>],
    ) -> f64 {
        let last = self.layers.len() - 1;
        let mut c = Interval::point(0.0);
        for k in (0..=last).rev() {
            let layer = &self.layers[k];
            // Through the affine map (and its rounding) of layer k: `back = W' lambda`,
            // in midpoint-radius sums row by row of `W`.
            let inp = layer.inp;
            let (mut mid, mut rad, mut mag) = (vec![0.0; inp], vec![0.0; inp], vec![0.0; inp]);
            let mut terms = 1;
            for (o, l) in lambda.iter().enumerate() {
                if *l == Interval::point(0.0) {
                    continue;
                }
                c = c.add(l.scale(layer.b[o] as f64));
                c = c.sub(Interval::point(l.mag() * rounding[k][o]));
                let (m, r) = l.mid_rad();
                let am = m.abs();
                let row = &layer.w[o * inp..(o + 1) * inp];
                for (((md, rd), mg), w) in mid.iter_mut().zip(&mut rad).zip(&mut mag).zip(row) {
                    let (w, aw) = (*w as f64, w.abs() as f64);
                    *md += w * m;
                    *rd += aw * r;
                    *mg += aw * am;
                }
                terms += 1;
            }
            let back: Vec<Interval> = (0..inp)
                .map(|i| {
                    sum_enclosure(mid[i], rad[i], mag[i], terms).unwrap_or_else(|| {
                        lambda
                            .iter()
                            .enumerate()
                            .fold(Interval::point(0.0), |b, (o, l)| {
                                if *l == Interval::point(0.0) {
                                    b
                                } else {
                                    b.add(l.scale(layer.w[o * inp + i] as f64))
                                }
                            })
                    })
                })
                .collect();
            if k == 0 {
                for (l, x) in back.iter().zip(input) {
                    c = c.add(l.mul(*x));
                }
                return c.lo;
            }
            // Through the ReLU of layer k - 1.
            lambda = back
                .iter()
                .zip(&pre[k - 1])
                .map(|(l, z)| {
                    if z.lo >= 0.0 {
                        *l
                    } else if z.hi <= 0.0 {
                        Interval::point(0.0)
                    } else if l.lo >= 0.0 {
                        // Lower side: `a >= alpha z`.
                        if z.hi > -z.lo {
                            *l
                        } else {
                            Interval::point(0.0)
                        }
                    } else if l.hi <= 0.0 {
                        // Upper side: `a <= s (z - l)`.
                        let s = Interval::point(z.hi)
                            .div(Interval::point(z.hi).sub(Interval::point(z.lo)));
                        let ls = l.mul(s);
                        c = c.sub(ls.mul(Interval::point(z.lo)));
                        ls
                    } else {
                        c = c.add(l.mul(Interval::new(0.0, z.hi)));
                        Interval::point(0.0)
                    }
                })
                .collect();
        }
        c.lo
    }
}

/// A ReLU network's bounds over one box, kept for [`Mlp::linear_form_lower`]: the
/// normalized features, each layer's pre-activations and rounding bounds, and per
/// output the denormalization's rounding bound (`None` where the saturation may act).
pub struct OutputRelaxation {
    input: Vec<Interval>,
    pre: Vec<Vec<Interval>>,
    rounding: Vec<Vec<f64>>,
    errors: Vec<Option<f64>>,
}

/// The activation over a pre-activation interval `y` (exact arithmetic).
fn activate_interval(a: Activation, y: &Interval) -> Interval {
    match a {
        Activation::Relu => relu_interval(y),
        Activation::Tanh => y.call1(crate::expr::Func1::Tanh),
    }
}

/// `max(y, 0)` over `y`; a value that may be NaN stays so (the kernel's `f32::max`
/// would give 0 for a NaN, but the NaN came from a feature the kernel computes as NaN
/// too, and no bound is claimed for it).
fn relu_interval(y: &Interval) -> Interval {
    if y.is_nan() {
        Interval::NAN
    } else {
        Interval::new(y.lo.max(0.0), y.hi.max(0.0))
    }
}

/// Opens safetensors bytes of one of cbfd's own formats (`what` names the file in
/// every error): the tensors and the metadata, its `format` tag checked.
/// An `F32` tensor's values (safetensors stores them little-endian).
pub(crate) fn f32_values(t: &safetensors::tensor::TensorView) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

pub(crate) fn open_tagged<'a>(
    bytes: &'a [u8],
    what: &'static str,
    format: &str,
) -> Result<(safetensors::SafeTensors<'a>, HashMap<String, String>)> {
    use safetensors::SafeTensors;
    let bad = |m: String| Error::argument(what, m);
    let (_, header) = SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let st =
        SafeTensors::deserialize(bytes).map_err(|e| bad(format!("corrupt or truncated ({e})")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    match meta.get("format") {
        Some(f) if f == format => Ok((st, meta)),
        Some(f) => Err(bad(format!("format `{f}` is not {format}"))),
        None => Err(bad("metadata `format` missing".into())),
    }
}

/// The least `f32` at or above `v` (`v` itself when it is one).
fn f32_at_least(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) < v {
        f.next_up()
    } else {
        f
    }
}
