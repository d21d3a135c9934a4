//! Training the MLP to imitate the expert, with candle (autograd, AdamW, MSE,
//! minibatches, early stopping on a held-out split).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use cbfd_core::error::{Error, Result};
use cbfd_core::model::Model;
use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use cbfd_core::scenario::{Loss, NnConfig};
use rand::rngs::Xoshiro256PlusPlus;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};

fn terr(e: candle_core::Error) -> Error {
    Error::Training(e.to_string())
}

/// Visited states and the expert's control at each (DAgger's `D`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    pub n: usize,
    pub m: usize,
    pub states: Vec<f64>,
    pub labels: Vec<f64>,
    /// Per sample: drawn over a certificate's layers (its witnesses, states in its
    /// falsified boxes, `dagger.layer_samples`) rather than along an episode.
    /// `nn.layer_share` weighs the two parts.
    pub from_layers: Vec<bool>,
}

impl Dataset {
    pub fn new(n: usize, m: usize) -> Self {
        Dataset {
            n,
            m,
            states: Vec::new(),
            labels: Vec::new(),
            from_layers: Vec::new(),
        }
    }
    pub fn len(&self) -> usize {
        self.labels.len() / self.m.max(1)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// A state visited along an episode, and its label.
    pub fn push(&mut self, x: &[f64], u: &[f64]) {
        self.push_from(x, u, false);
    }
    /// A state drawn over a certificate's layers, and its label.
    pub fn push_from_layers(&mut self, x: &[f64], u: &[f64]) {
        self.push_from(x, u, true);
    }
    fn push_from(&mut self, x: &[f64], u: &[f64], from_layers: bool) {
        self.states.extend_from_slice(&x[..self.n]);
        self.labels.extend_from_slice(&u[..self.m]);
        self.from_layers.push(from_layers);
    }
    pub fn extend(&mut self, other: &Dataset) {
        self.states.extend_from_slice(&other.states);
        self.labels.extend_from_slice(&other.labels);
        self.from_layers.extend_from_slice(&other.from_layers);
    }
    pub fn state(&self, i: usize) -> &[f64] {
        &self.states[i * self.n..(i + 1) * self.n]
    }
    pub fn label(&self, i: usize) -> &[f64] {
        &self.labels[i * self.m..(i + 1) * self.m]
    }

    /// As safetensors (`states` `[N, n]`, `labels` `[N, m]`, f64; `from_layers`
    /// `[N]`, u8 0 or 1).
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        use safetensors::tensor::{Dtype, TensorView};
        let sb: Vec<u8> = self.states.iter().flat_map(|v| v.to_le_bytes()).collect();
        let lb: Vec<u8> = self.labels.iter().flat_map(|v| v.to_le_bytes()).collect();
        let fb: Vec<u8> = self.from_layers.iter().map(|&f| f as u8).collect();
        let n = self.len();
        let views = vec![
            ("from_layers", TensorView::new(Dtype::U8, vec![n], &fb)),
            ("labels", TensorView::new(Dtype::F64, vec![n, self.m], &lb)),
            ("states", TensorView::new(Dtype::F64, vec![n, self.n], &sb)),
        ];
        let views: Vec<(&str, TensorView)> = views
            .into_iter()
            .map(|(k, v)| {
                v.map(|v| (k, v))
                    .map_err(|e| Error::Training(e.to_string()))
            })
            .collect::<Result<_>>()?;
        safetensors::serialize(views, None).map_err(|e| Error::Training(e.to_string()))
    }

    pub fn from_safetensors(bytes: &[u8]) -> Result<Dataset> {
        let bad = |m: String| Error::argument("dataset", m);
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("corrupt ({e})")))?;
        let read = |name: &str| -> Result<(Vec<usize>, Vec<f64>)> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("`{name}` missing")))?;
            if t.dtype() != safetensors::Dtype::F64 || t.shape().len() != 2 {
                return Err(bad(format!("`{name}` is not a 2-D f64 tensor")));
            }
            let v: Vec<f64> = t
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("`{name}` has a non-finite value ({})", v[i])));
            }
            Ok((t.shape().to_vec(), v))
        };
        let (ss, states) = read("states")?;
        let (ls, labels) = read("labels")?;
        if ss[0] != ls[0] {
            return Err(bad("states and labels differ in length".into()));
        }
        // A dataset written without it holds episodes alone.
        let from_layers = match st.tensor("from_layers") {
            Err(_) => vec![false; ss[0]],
            Ok(t) => {
                if t.dtype() != safetensors::Dtype::U8 || t.shape() != [ss[0]] {
                    return Err(bad(format!(
                        "`from_layers` is not a u8 tensor of {} samples",
                        ss[0]
                    )));
                }
                t.data()
                    .iter()
                    .map(|&b| match b {
                        0 | 1 => Ok(b == 1),
                        _ => Err(bad(format!("`from_layers` holds {b}, not 0 or 1"))),
                    })
                    .collect::<Result<_>>()?
            }
        };
        Ok(Dataset {
            n: ss[1],
            m: ls[1],
            states,
            labels,
            from_layers,
        })
    }
}

/// What training did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TrainReport {
    pub samples: usize,
    pub epochs: usize,
    pub train_loss: f64,
    pub val_loss: f64,
}

struct Params {
    w: Vec<Var>,
    b: Vec<Var>,
}

fn forward(p: &Params, act: Activation, x: &Tensor) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    let last = p.w.len() - 1;
    for k in 0..p.w.len() {
        h = h
            .matmul(&p.w[k].as_tensor().t()?)?
            .broadcast_add(p.b[k].as_tensor())?;
        if k != last {
            h = match act {
                Activation::Relu => h.relu()?,
                Activation::Tanh => h.tanh()?,
            };
        }
    }
    Ok(h)
}

fn mean_std(v: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (v.len() / dim).max(1) as f64;
    let mut mean = vec![0.0f64; dim];
    for row in v.chunks_exact(dim) {
        for (m, x) in mean.iter_mut().zip(row) {
            *m += *x as f64 / n;
        }
    }
    let mut var = vec![0.0f64; dim];
    for row in v.chunks_exact(dim) {
        for ((s, x), m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (*x as f64 - m).powi(2) / n;
        }
    }
    (
        mean.iter().map(|m| *m as f32).collect(),
        var.iter().map(|s| (s.sqrt() as f32).max(1e-3)).collect(),
    )
}

/// Every sample's robust rows `a_i . u >= b_i` in the normalized output
/// `p = (u - mean) / std`, scaled to unit normal: `A_i . p >= B_i` with
/// `A_i = (a_i * std) / |a_i * std|`, `B_i = (b_i - a_i . mean) / |a_i * std|`, so that
/// `A_i . p - B_i` is the signed distance to the row. Flattened `(N, k, m)` and `(N, k)`.
fn normalized_rows(sc: &Model, data: &Dataset, mean: &[f32], std: &[f32]) -> (Vec<f32>, Vec<f32>) {
    use cbfd_core::qp::admits_control;
    let (k, m) = (sc.barriers.len(), sc.system.m());
    let mut a = vec![0.0f32; data.len() * k * m];
    let mut b = vec![-1.0f32; data.len() * k];
    for i in 0..data.len() {
        let rows = sc.rows(data.state(i), true);
        if !admits_control(&rows, sc.system.u_box.as_ref(), m) {
            continue;
        }
        for (r, c) in rows.rows().iter().enumerate() {
            let scaled: Vec<f64> = (0..m).map(|j| c.a[j] * std[j] as f64).collect();
            let norm = scaled.iter().map(|v| v * v).sum::<f64>().sqrt();
            let offset: f64 = (0..m).map(|j| c.a[j] * mean[j] as f64).sum();
            if !(norm > 1e-9 && c.b.is_finite()) {
                continue;
            }
            for j in 0..m {
                a[(i * k + r) * m + j] = (scaled[j] / norm) as f32;
            }
            b[i * k + r] = ((c.b - offset) / norm) as f32;
        }
    }
    (a, b)
}

/// The training set's features and labels, standardized: by the warm start's
/// statistics when given (its network reads its inputs so), else by the data's.
struct Normalized {
    feats: Vec<f32>,
    labels: Vec<f32>,
    inputs: (Vec<f32>, Vec<f32>),
    outputs: (Vec<f32>, Vec<f32>),
}

fn normalized(features: &FeatureMap, data: &Dataset, m: usize, warm: Option<&Mlp>) -> Normalized {
    let d = features.dim();
    let n_all = data.len();
    let mut feats = vec![0.0f32; n_all * d];
    let mut labels = vec![0.0f32; n_all * m];
    for i in 0..n_all {
        features.apply(data.state(i), &mut feats[i * d..(i + 1) * d]);
        for j in 0..m {
            labels[i * m + j] = data.label(i)[j] as f32;
        }
    }
    let ((in_mean, in_std), (out_mean, out_std)) = match warm {
        Some(w) => (
            (w.in_mean.clone(), w.in_std.clone()),
            (w.out_mean.clone(), w.out_std.clone()),
        ),
        None => (mean_std(&feats, d), mean_std(&labels, m)),
    };
    for row in feats.chunks_exact_mut(d) {
        for k in 0..d {
            row[k] = (row[k] - in_mean[k]) / in_std[k];
        }
    }
    for row in labels.chunks_exact_mut(m) {
        for k in 0..m {
            row[k] = (row[k] - out_mean[k]) / out_std[k];
        }
    }
    Normalized {
        feats,
        labels,
        inputs: (in_mean, in_std),
        outputs: (out_mean, out_std),
    }
}

/// The layers' starting weights: the warm start's (checked by [`warm_start_mismatch`]),
/// else He (ReLU) or Glorot (tanh) uniform, seeded.
fn initial_params(
    widths: &[usize],
    warm: Option<&Mlp>,
    act: Activation,
    rng: &mut Xoshiro256PlusPlus,
    dev: &Device,
) -> Result<Params> {
    let mut params = Params {
        w: vec![],
        b: vec![],
    };
    for k in 0..widths.len() - 1 {
        let (inp, out) = (widths[k], widths[k + 1]);
        let (w, b): (Vec<f32>, Vec<f32>) = match warm {
            Some(wm) => (wm.layers[k].w.clone(), wm.layers[k].b.clone()),
            None => {
                // He (relu) or Glorot (tanh) uniform initialization, seeded.
                let bound = match act {
                    Activation::Relu => (6.0 / inp as f64).sqrt(),
                    Activation::Tanh => (6.0 / (inp + out) as f64).sqrt(),
                };
                (
                    (0..inp * out)
                        .map(|_| rng.random_range(-bound..bound) as f32)
                        .collect(),
                    vec![0.0; out],
                )
            }
        };
        params.w.push(
            Var::from_tensor(&Tensor::from_vec(w, (out, inp), dev).map_err(terr)?).map_err(terr)?,
        );
        params
            .b
            .push(Var::from_tensor(&Tensor::from_vec(b, out, dev).map_err(terr)?).map_err(terr)?);
    }
    Ok(params)
}

// Huber with delta = 1 standard deviation of the labels: quadratic for ordinary
// errors, linear for the expert's rare huge controls near singular states.
fn imitation_loss(huber: bool, pred: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    if !huber {
        return candle_nn::loss::mse(pred, y);
    }
    let e = (pred - y)?;
    let a = e.abs()?;
    let quad = (e.sqr()? * 0.5)?;
    let lin = (a.clone() - 0.5)?;
    a.le(1.0)?.where_cond(&quad, &lin)?.mean_all()
}

/// A network of `layers` for `sc`, with its normalization, unsaturated.
fn network_of(
    sc: &Model,
    features: FeatureMap,
    activation: Activation,
    (in_mean, in_std): (Vec<f32>, Vec<f32>),
    (out_mean, out_std): (Vec<f32>, Vec<f32>),
    layers: Vec<Layer>,
) -> Mlp {
    Mlp {
        features,
        activation,
        in_mean,
        in_std,
        out_mean,
        out_std,
        layers,
        u_lower: None,
        u_upper: None,
        scenario_name: sc.name.clone(),
        scenario_hash: sc.hash,
        iteration: 0,
        metrics: String::new(),
    }
}

/// The data as tensors: a tenth for validation, the rest for training, each with its
/// robust rows (in the normalized output) when the row loss is on.
struct Split {
    x_tr: Tensor,
    y_tr: Tensor,
    x_val: Tensor,
    y_val: Tensor,
    /// `((a, b) of training, (a, b) of validation)`.
    rows: Option<((Tensor, Tensor), (Tensor, Tensor))>,
    n_tr: usize,
    /// [`Dataset::from_layers`] of the training and the validation samples, in order.
    tr_from_layers: Vec<bool>,
    val_from_layers: Vec<bool>,
}

#[allow(clippy::too_many_arguments)]
fn split(
    sc: &Model,
    data: &Dataset,
    cfg: &NnConfig,
    (feats, d): (&[f32], usize),
    (labels, m): (&[f32], usize),
    (out_mean, out_std): (&[f32], &[f32]),
    rng: &mut Xoshiro256PlusPlus,
    dev: &Device,
) -> Result<Split> {
    let n_all = data.len();
    let mut order: Vec<usize> = (0..n_all).collect();
    order.shuffle(rng);
    let n_val = (n_all / 10).max(1);
    let (val_idx, train_idx) = order.split_at(n_val);
    let gather = |idx: &[usize], src: &[f32], w: usize| -> candle_core::Result<Tensor> {
        let mut v = Vec::with_capacity(idx.len() * w);
        for &i in idx {
            v.extend_from_slice(&src[i * w..(i + 1) * w]);
        }
        Tensor::from_vec(v, (idx.len(), w), dev)
    };
    let x_tr = gather(train_idx, feats, d).map_err(terr)?;
    let y_tr = gather(train_idx, labels, m).map_err(terr)?;
    let x_val = gather(val_idx, feats, d).map_err(terr)?;
    let y_val = gather(val_idx, labels, m).map_err(terr)?;
    // The robust rows at every sample, in the normalized output, for the row loss.
    let k = sc.barriers.len();
    let rows = (cfg.row_loss > 0.0).then(|| {
        let (a, b) = normalized_rows(sc, data, out_mean, out_std);
        let rows_of = |idx: &[usize]| -> candle_core::Result<(Tensor, Tensor)> {
            Ok((
                gather(idx, &a, k * m)?.reshape((idx.len(), k, m))?,
                gather(idx, &b, k)?,
            ))
        };
        Ok::<_, candle_core::Error>((rows_of(train_idx)?, rows_of(val_idx)?))
    });
    let rows = rows.transpose().map_err(terr)?;
    let from_layers = |idx: &[usize]| -> Vec<bool> {
        idx.iter()
            .map(|&i| data.from_layers.get(i).copied().unwrap_or(false))
            .collect()
    };
    Ok(Split {
        x_tr,
        y_tr,
        x_val,
        y_val,
        rows,
        n_tr: train_idx.len(),
        tr_from_layers: from_layers(train_idx),
        val_from_layers: from_layers(val_idx),
    })
}

/// The network's widths: the features, the hidden layers, the inputs.
fn layer_widths(features: usize, hidden: &[usize], inputs: usize) -> Vec<usize> {
    let mut widths = vec![features];
    widths.extend(hidden);
    widths.push(inputs);
    widths
}

/// AdamW over every weight and bias, at the file's learning rate and weight decay.
fn optimizer(params: &Params, cfg: &NnConfig) -> Result<AdamW> {
    let vars: Vec<Var> = params.w.iter().chain(&params.b).cloned().collect();
    AdamW::new(
        vars,
        ParamsAdamW {
            lr: cfg.learning_rate,
            weight_decay: cfg.weight_decay,
            ..Default::default()
        },
    )
    .map_err(terr)
}

/// The layers' weights and biases, copied out (the best epoch's are kept).
fn snapshot(p: &Params) -> candle_core::Result<Vec<(Vec<f32>, Vec<f32>)>> {
    p.w.iter()
        .zip(&p.b)
        .map(|(w, b)| {
            Ok((
                w.as_tensor().flatten_all()?.to_vec1()?,
                b.as_tensor().to_vec1()?,
            ))
        })
        .collect()
}

/// Why `warm` cannot start the training `cfg` asks for, if it cannot: its weights are
/// taken as they are, so it must be the same function of the same inputs (`[nn]`'s
/// layers, activation and feature map, and the model's inputs).
pub fn warm_start_mismatch(model: &Model, cfg: &NnConfig, warm: &Mlp) -> Result<Option<String>> {
    let features = FeatureMap::configured(model, cfg.features.as_deref())?;
    Ok(if warm.hidden() != cfg.hidden {
        Some(format!(
            "hidden layers {:?} are not nn.hidden {:?}",
            warm.hidden(),
            cfg.hidden
        ))
    } else if warm.activation != cfg.activation {
        Some(format!(
            "activation {:?} is not nn.activation {:?}",
            warm.activation, cfg.activation
        ))
    } else if warm.features != features {
        Some("inputs are not nn.features".into())
    } else if warm.outputs() != model.system.m() {
        Some(format!(
            "{} outputs are not the model's {} inputs",
            warm.outputs(),
            model.system.m()
        ))
    } else {
        None
    })
}

/// Trains on `data`; `warm` (a previous iteration's network) is the starting point
/// when given, and must fit (`warm_start_mismatch`). `on_epoch(epoch, train_loss,
/// val_loss)` reports progress.
pub fn train(
    sc: &Model,
    data: &Dataset,
    cfg: &NnConfig,
    warm: Option<&Mlp>,
    seed: u64,
    on_epoch: &mut dyn FnMut(usize, f64, f64),
) -> Result<(Mlp, TrainReport)> {
    if data.len() < 2 {
        return Err(Error::Training(format!(
            "needs at least 2 samples, got {}",
            data.len()
        )));
    }
    if let Some(why) = warm
        .map(|w| warm_start_mismatch(sc, cfg, w))
        .transpose()?
        .flatten()
    {
        return Err(Error::Training(format!("the warm start's {why}")));
    }
    let dev = Device::Cpu;
    let features = FeatureMap::configured(sc, cfg.features.as_deref())?;
    let act = cfg.activation;
    let (d, m) = (features.dim(), sc.system.m());
    let n_all = data.len();
    let Normalized {
        feats,
        labels,
        inputs: (in_mean, in_std),
        outputs: (out_mean, out_std),
    } = normalized(&features, data, m, warm);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let Split {
        x_tr,
        y_tr,
        x_val,
        y_val,
        rows,
        n_tr,
        tr_from_layers,
        val_from_layers,
    } = split(
        sc,
        data,
        cfg,
        (&feats, d),
        (&labels, m),
        (&out_mean, &out_std),
        &mut rng,
        &dev,
    )?;

    let widths = layer_widths(d, &cfg.hidden, m);
    let params = initial_params(&widths, warm, act, &mut rng, &dev)?;
    let mut opt = optimizer(&params, cfg)?;
    let huber = cfg.loss == Loss::Huber;
    let imitation = |pred: &Tensor, y: &Tensor| imitation_loss(huber, pred, y);
    // `relu(margin - dist)` per row; rows where no control meets them all are zero
    // rows with `b = -1`, which cost nothing.
    let row_penalty = |pred: &Tensor, (a, b): &(Tensor, Tensor)| -> candle_core::Result<Tensor> {
        let dist = (a.broadcast_mul(&pred.unsqueeze(1)?)?.sum(2)? - b)?;
        (dist.neg()? + cfg.row_margin)?.relu()?.mean_all()? * cfg.row_loss
    };
    let loss_of = |p: &Params,
                   x: &Tensor,
                   y: &Tensor,
                   rows: Option<(Tensor, Tensor)>|
     -> candle_core::Result<Tensor> {
        let pred = forward(p, act, x)?;
        let loss = imitation(&pred, y)?;
        match rows {
            Some(r) => loss + row_penalty(&pred, &r)?,
            None => Ok(loss),
        }
    };
    // With `nn.layer_share`, each epoch draws the layers' states and the episodes'
    // at that share (each part cycled if it is short), and validates alike; a dataset
    // without both parts (the first network's) is drawn as a whole.
    let mut shares = cfg.layer_share.and_then(|share| {
        let part = |of: &[bool], layers: bool| -> Vec<u32> {
            (0..of.len() as u32)
                .filter(|&i| of[i as usize] == layers)
                .collect()
        };
        let (layers, episodes) = (part(&tr_from_layers, true), part(&tr_from_layers, false));
        let (val_layers, val_episodes) =
            (part(&val_from_layers, true), part(&val_from_layers, false));
        [&layers, &episodes, &val_layers, &val_episodes]
            .iter()
            .all(|p| !p.is_empty())
            .then_some((share, layers, episodes, val_layers, val_episodes))
    });
    let pick = |idx: &[u32], t: &Tensor| -> candle_core::Result<Tensor> {
        t.index_select(&Tensor::from_slice(idx, idx.len(), &dev)?, 0)
    };
    let val_rows = rows.as_ref().map(|(_, v)| v.clone());
    // `(weight, x, y, rows)` of each part of the validation loss.
    type ValPart = (f64, Tensor, Tensor, Option<(Tensor, Tensor)>);
    let val_parts: Vec<ValPart> = match &shares {
        None => vec![(1.0, x_val.clone(), y_val.clone(), val_rows)],
        Some((share, _, _, val_layers, val_episodes)) => {
            [(*share, val_layers), (1.0 - share, val_episodes)]
                .into_iter()
                .map(|(w, idx)| -> candle_core::Result<ValPart> {
                    let rows = val_rows
                        .as_ref()
                        .map(|(a, b)| Ok::<_, candle_core::Error>((pick(idx, a)?, pick(idx, b)?)))
                        .transpose()?;
                    Ok((w, pick(idx, &x_val)?, pick(idx, &y_val)?, rows))
                })
                .collect::<candle_core::Result<_>>()
                .map_err(terr)?
        }
    };
    let mut best = (f64::INFINITY, snapshot(&params).map_err(terr)?, 0.0);
    let mut since_best = 0;
    let mut epochs = 0;
    let mut perm: Vec<u32> = (0..n_tr as u32).collect();
    for epoch in 0..cfg.epochs {
        let mut total = 0.0;
        let mut batches = 0;
        let take = cfg.samples_per_epoch.min(n_tr);
        let drawn: &[u32] = match &mut shares {
            None => {
                perm.shuffle(&mut rng);
                &perm[..take]
            }
            Some((share, layers, episodes, _, _)) => {
                let from_layers = (*share * take as f64).round() as usize;
                layers.shuffle(&mut rng);
                episodes.shuffle(&mut rng);
                perm.clear();
                perm.extend(layers.iter().cycle().take(from_layers));
                perm.extend(episodes.iter().cycle().take(take - from_layers));
                perm.shuffle(&mut rng);
                &perm
            }
        };
        for chunk in drawn.chunks(cfg.batch_size) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &dev).map_err(terr)?;
            let xb = x_tr.index_select(&idx, 0).map_err(terr)?;
            let yb = y_tr.index_select(&idx, 0).map_err(terr)?;
            let rb = rows
                .as_ref()
                .map(|((a, b), _)| -> candle_core::Result<(Tensor, Tensor)> {
                    Ok((a.index_select(&idx, 0)?, b.index_select(&idx, 0)?))
                })
                .transpose()
                .map_err(terr)?;
            let loss = loss_of(&params, &xb, &yb, rb).map_err(terr)?;
            opt.backward_step(&loss).map_err(terr)?;
            total += loss
                .to_dtype(DType::F64)
                .and_then(|l| l.to_scalar::<f64>())
                .map_err(terr)?;
            batches += 1;
        }
        let train_loss = total / batches.max(1) as f64;
        let mut val = 0.0;
        for (weight, x, y, r) in &val_parts {
            val += weight
                * loss_of(&params, x, y, r.clone())
                    .and_then(|l| l.to_dtype(DType::F64))
                    .and_then(|l| l.to_scalar::<f64>())
                    .map_err(terr)?;
        }
        epochs = epoch + 1;
        on_epoch(epochs, train_loss, val);
        if !val.is_finite() {
            return Err(Error::Training(format!(
                "validation loss diverged at epoch {epochs}"
            )));
        }
        if val < best.0 {
            best = (val, snapshot(&params).map_err(terr)?, train_loss);
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= cfg.patience {
                break;
            }
        }
    }
    let (val_loss, weights, train_loss) = best;
    let layers = weights
        .into_iter()
        .enumerate()
        .map(|(k, (w, b))| Layer::new(widths[k], widths[k + 1], w, b))
        .collect();
    let mlp = network_of(
        sc,
        features,
        act,
        (in_mean, in_std),
        (out_mean, out_std),
        layers,
    )
    .saturated_to(sc);
    mlp.validate()?;
    Ok((
        mlp,
        TrainReport {
            samples: n_all,
            epochs,
            train_loss,
            val_loss,
        },
    ))
}

/// The training-graph forward pass on one input (for holding the f32 inference
/// path equal to it in tests).
pub fn reference_forward(mlp: &Mlp, x: &[f64]) -> Result<Vec<f64>> {
    let dev = Device::Cpu;
    let d = mlp.features.dim();
    let mut f = vec![0.0f32; d];
    mlp.features.apply(x, &mut f);
    for k in 0..d {
        f[k] = (f[k] - mlp.in_mean[k]) / mlp.in_std[k];
    }
    let mut params = Params {
        w: vec![],
        b: vec![],
    };
    for l in &mlp.layers {
        params.w.push(
            Var::from_tensor(&Tensor::from_vec(l.w.clone(), (l.out, l.inp), &dev).map_err(terr)?)
                .map_err(terr)?,
        );
        params.b.push(
            Var::from_tensor(&Tensor::from_vec(l.b.clone(), l.out, &dev).map_err(terr)?)
                .map_err(terr)?,
        );
    }
    let x = Tensor::from_vec(f, (1, d), &dev).map_err(terr)?;
    let y: Vec<f32> = forward(&params, mlp.activation, &x)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .map_err(terr)?;
    Ok(y.iter()
        .enumerate()
        .map(|(j, v)| {
            let mut u = v * mlp.out_std[j] + mlp.out_mean[j];
            if let (Some(lo), Some(hi)) = (&mlp.u_lower, &mlp.u_upper) {
                u = u.clamp(lo[j], hi[j]);
            }
            u as f64
        })
        .collect())
}
