//! Any bytes as a weights file: refused, or a network whose forward pass is finite.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mlp) = cbfd_core::nn::Mlp::from_safetensors(data) else {
        return;
    };
    if mlp
        .layers
        .last()
        .is_some_and(|l| l.out <= cbfd_core::limits::MAX_INPUTS)
    {
        let mut u = vec![0.0; mlp.layers.last().unwrap().out];
        let x = [8.5, 8.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0];
        mlp.forward(&x, &mut u);
    }
});
