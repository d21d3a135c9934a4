//! Networks trained in PyTorch: an `nn.Sequential` of `nn.Linear` layers with one
//! activation between them (`nn.ReLU` or `nn.Tanh`, none after the last), its
//! `state_dict` saved with safetensors (`safetensors.torch.save_file(net.state_dict(),
//! path)`). PyTorch's `Linear` computes `y = x W^T + b` with `W` of shape
//! `[out, in]`, the layout of [`Layer::new`]. The network reads the scenario's
//! feature map, normalized as given, and is bound to the scenario (its hash), so
//! that it runs, trains no further and certifies like one cbfd trained.

use crate::error::{Error, Result};
use crate::model::Model;
use crate::nn::{Activation, FeatureMap, Layer, Mlp};
use std::collections::BTreeMap;

/// What the state_dict does not hold: the inputs it reads, its activation, and the
/// normalization around it (`None`: identity).
#[derive(Clone, Debug)]
pub struct TorchImport {
    pub features: FeatureMap,
    pub activation: Activation,
    pub input_mean: Option<Vec<f32>>,
    pub input_std: Option<Vec<f32>>,
    pub output_mean: Option<Vec<f32>>,
    pub output_std: Option<Vec<f32>>,
}

impl TorchImport {
    /// The scenario's own: its feature map (`nn.features`) and `nn.activation`, no
    /// normalization.
    pub fn for_scenario(sc: &crate::Scenario) -> Result<TorchImport> {
        Ok(TorchImport {
            features: FeatureMap::configured(&sc.model, sc.run.nn.features.as_deref())?,
            activation: sc.run.nn.activation,
            input_mean: None,
            input_std: None,
            output_mean: None,
            output_std: None,
        })
    }
}

/// The `Linear` layers of a state_dict, in order: every tensor is
/// `[prefix.]K.weight` or `[prefix.]K.bias` with one prefix, `K` the module's index.
fn linear_layers(st: &safetensors::SafeTensors) -> Result<Vec<(String, Layer)>> {
    let bad = |m: String| Error::argument("torch weights", m);
    let mut found: BTreeMap<usize, (Option<String>, Option<String>)> = BTreeMap::new();
    let mut prefix: Option<String> = None;
    for name in st.names() {
        let (head, kind) = name
            .rsplit_once('.')
            .filter(|(_, k)| *k == "weight" || *k == "bias")
            .ok_or_else(|| bad(format!("tensor `{name}` is not a layer's weight or bias")))?;
        let (pre, index) = match head.rsplit_once('.') {
            Some((p, i)) => (p.to_string(), i),
            None => (String::new(), head),
        };
        let index: usize = index.parse().map_err(|_| {
            bad(format!(
                "tensor `{name}`: not an nn.Sequential's (`K.weight`, `K.bias`)"
            ))
        })?;
        match &prefix {
            Some(p) if *p != pre => {
                return Err(bad(format!(
                    "tensors of two modules, `{p}` and `{pre}`: save the nn.Sequential alone"
                )))
            }
            _ => prefix = Some(pre),
        }
        let slot = found.entry(index).or_default();
        if kind == "weight" {
            slot.0 = Some(name.to_string());
        } else {
            slot.1 = Some(name.to_string());
        }
    }
    if found.is_empty() {
        return Err(bad("no tensors".into()));
    }
    let tensor = |name: &str, rank: usize| -> Result<(Vec<usize>, Vec<f32>)> {
        let t = st
            .tensor(name)
            .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
        if t.dtype() != safetensors::Dtype::F32 {
            return Err(bad(format!(
                "tensor `{name}` is {:?}; the kernel runs f32 (save after `net.float()`)",
                t.dtype()
            )));
        }
        if t.shape().len() != rank {
            return Err(bad(format!(
                "tensor `{name}` has shape {:?}, expected rank {rank}",
                t.shape()
            )));
        }
        Ok((t.shape().to_vec(), crate::nn::f32_values(&t)))
    };
    let mut layers = Vec::new();
    for (index, (weight, bias)) in found {
        let weight =
            weight.ok_or_else(|| bad(format!("layer {index} has a bias but no weight")))?;
        let (shape, w) = tensor(&weight, 2)?;
        let (out, inp) = (shape[0], shape[1]);
        let b = match bias {
            Some(name) => {
                let (bs, b) = tensor(&name, 1)?;
                if bs[0] != out {
                    return Err(bad(format!(
                        "tensor `{name}` has {} entries for {out} outputs",
                        bs[0]
                    )));
                }
                b
            }
            // `nn.Linear(.., bias=False)`.
            None => vec![0.0; out],
        };
        layers.push((weight, Layer::new(inp, out, w, b)));
    }
    Ok(layers)
}

/// The network of a PyTorch state_dict (safetensors bytes) for `model`, saturated
/// to the model's `U` like the networks cbfd trains. Errors name the tensor or the
/// normalization that does not fit.
pub fn from_state_dict(bytes: &[u8], model: &Model, import: &TorchImport) -> Result<Mlp> {
    let bad = |m: String| Error::argument("torch weights", m);
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let named = linear_layers(&st)?;
    let (d, m) = (import.features.dim(), model.system.m());
    let mut inp = d;
    for (name, l) in &named {
        if l.inp != inp {
            return Err(bad(format!(
                "tensor `{name}` takes {} inputs where {inp} arrive ({d} features: {})",
                l.inp,
                import.features.name()
            )));
        }
        inp = l.out;
    }
    if inp != m {
        return Err(bad(format!(
            "the last layer has {inp} outputs; the system has {m} inputs"
        )));
    }
    let norm = |v: &Option<Vec<f32>>, len: usize, fill: f32, what: &str| -> Result<Vec<f32>> {
        match v {
            None => Ok(vec![fill; len]),
            Some(v) if v.len() == len => Ok(v.clone()),
            Some(v) => Err(Error::argument(
                what,
                format!("needs {len} entries, got {}", v.len()),
            )),
        }
    };
    let mlp = Mlp {
        features: import.features.clone(),
        activation: import.activation,
        in_mean: norm(&import.input_mean, d, 0.0, "input-mean")?,
        in_std: norm(&import.input_std, d, 1.0, "input-std")?,
        out_mean: norm(&import.output_mean, m, 0.0, "output-mean")?,
        out_std: norm(&import.output_std, m, 1.0, "output-std")?,
        layers: named.into_iter().map(|(_, l)| l).collect(),
        u_lower: None,
        u_upper: None,
        scenario_name: model.name.clone(),
        scenario_hash: model.hash,
        iteration: 0,
        metrics: "imported from a PyTorch state_dict".into(),
    }
    .saturated_to(model);
    mlp.validate()?;
    Ok(mlp)
}

/// Whether `bytes` look like a PyTorch state_dict rather than cbfd's own weights
/// (for an error that says what to do with one).
pub fn is_state_dict(bytes: &[u8]) -> bool {
    safetensors::SafeTensors::deserialize(bytes)
        .is_ok_and(|st| !st.names().is_empty() && linear_layers(&st).is_ok())
}
