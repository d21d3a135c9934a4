// Experiment: retrain on a DAgger dataset with a longer budget.
use cbfd_core::{nn::Mlp, Scenario};
use cbfd_learn::train::{train, Dataset};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let sc = Scenario::from_file(a[1].as_ref()).unwrap();
    let data = Dataset::from_safetensors(&std::fs::read(&a[2]).unwrap()).unwrap();
    let warm =
        (a[3] != "-").then(|| Mlp::from_safetensors(&std::fs::read(&a[3]).unwrap()).unwrap());
    let mut cfg = sc.run.nn.clone();
    cfg.epochs = a[5].parse().unwrap();
    cfg.samples_per_epoch = a[6].parse().unwrap();
    cfg.patience = a[7].parse().unwrap();
    cfg.learning_rate = a[8].parse().unwrap();
    if let Some(h) = a.get(9) {
        cfg.hidden = h.split(',').map(|s| s.parse().unwrap()).collect();
    }
    let t = std::time::Instant::now();
    let (mlp, rep) = train(
        &sc.model,
        &data,
        &cfg,
        warm.as_ref(),
        7,
        &mut |e, tl, vl| {
            if e % 10 == 0 {
                eprintln!(
                    "epoch {e} train {tl:.4} val {vl:.4} {:.0}s",
                    t.elapsed().as_secs_f64()
                )
            }
        },
    )
    .unwrap();
    eprintln!("{rep:?}");
    std::fs::write(&a[4], mlp.to_safetensors().unwrap()).unwrap();
}
