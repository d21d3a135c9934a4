//! Reading and writing weights files (the I/O around `cbfd_core::nn`): the daemon
//! reads them (so the Python module, which links no client, reads them too), the
//! clients write them.

use crate::files::write_atomic;
use cbfd_core::nn::Mlp;
use std::path::Path;

pub use cbfd_daemon::policies::{load_weights as load, load_weights_opt as load_opt};

pub fn save(path: &Path, mlp: &Mlp) -> anyhow::Result<()> {
    write_atomic(path, &mlp.to_safetensors()?)
}

/// `cbfd import-torch`: a PyTorch state_dict ([`cbfd_core::torch`]) read with the
/// scenario's feature map (`nn.features`) and the given activation (default
/// `nn.activation`) and normalization (input mean and std, output mean and std),
/// checked, and written as a weights file for the scenario.
pub fn import_torch(
    config: &Path,
    state_dict: &Path,
    activation: Option<&str>,
    [input_mean, input_std, output_mean, output_std]: [Option<Vec<f64>>; 4],
    out: &Path,
) -> anyhow::Result<()> {
    use cbfd_core::nn::Activation;
    use cbfd_core::torch::{from_state_dict, TorchImport};
    let sc = crate::load_scenario(config)?;
    let f32s = |v: Option<Vec<f64>>| v.map(|v| v.iter().map(|x| *x as f32).collect());
    let mut import = TorchImport::for_scenario(&sc)?;
    if let Some(a) = activation {
        import.activation =
            Activation::parse(a).map_err(|e| anyhow::anyhow!("argument `--activation`: {e}"))?;
    }
    import.input_mean = f32s(input_mean);
    import.input_std = f32s(input_std);
    import.output_mean = f32s(output_mean);
    import.output_std = f32s(output_std);
    let bytes = std::fs::read(state_dict)
        .map_err(|e| anyhow::anyhow!("state_dict `{}`: {e}", state_dict.display()))?;
    let mlp = from_state_dict(&bytes, &sc.model, &import)
        .map_err(|e| anyhow::anyhow!("state_dict `{}`: {e}", state_dict.display()))?;
    save(out, &mlp)?;
    let mut widths = vec![mlp.features.dim()];
    widths.extend(mlp.layers.iter().map(|l| l.out));
    println!(
        "{}: layers {widths:?}, {}, for scenario `{}` (digest {:016x})",
        out.display(),
        mlp.activation.name(),
        sc.model.name,
        mlp.digest()
    );
    Ok(())
}
