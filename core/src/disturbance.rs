//! Disturbance signals `w(t)` within the box `W`: the generators of `cbfd simulate`
//! and the plant.

use crate::error::{Error, Result};
use crate::limits::MAX_DISTURBANCES;
use crate::system::{BoxSet, System};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use std::fmt;
use std::str::FromStr;

/// Which signal to apply, as named on the command line.
#[derive(Clone, Debug, PartialEq)]
pub enum DisturbanceSpec {
    /// `none`: `w = 0`.
    None,
    /// `constant:<w>` or `constant:<w1>,<w2>,..`: the same value on every channel, or one each.
    Constant(Vec<f64>),
    /// `random`: a smooth, bounded, Lipschitz signal (a sum of sinusoids), seeded;
    /// with `disturbance.rate_bound`, its frequencies are scaled so that
    /// `|w_k'| <= L_k`.
    Random,
    /// `worst`: at each step the `w` in `W` that minimizes the smallest `psi_m` over
    /// the barriers at the applied `u` ([`crate::model::Model::worst_disturbance`]);
    /// with `disturbance.rate_bound`, `w` turns toward it at the bound, `L_k` per
    /// second, so the signal stays in the class the certificate covers.
    Worst,
    /// `knots:<period>:<w0>,<w1>,..[;<channel 2>..]`: piecewise linear through the
    /// values at `t = 0, period, 2 period, ..`, held after the last. The falsifier's
    /// signals, replayable from the command line.
    Knots { period: f64, values: Vec<Vec<f64>> },
}

impl FromStr for DisturbanceSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |m: &str| Error::argument("disturbance", format!("`{s}`: {m}"));
        match s {
            "none" => Ok(DisturbanceSpec::None),
            "random" => Ok(DisturbanceSpec::Random),
            "worst" => Ok(DisturbanceSpec::Worst),
            _ if s.starts_with("knots:") => {
                let rest = &s["knots:".len()..];
                let (period, values) = rest
                    .split_once(':')
                    .ok_or_else(|| bad("expected knots:<period>:<w0>,<w1>,..[;..]"))?;
                let period: f64 = period
                    .trim()
                    .parse()
                    .map_err(|e| bad(&format!("period: not a number ({e})")))?;
                if !(period.is_finite() && period > 0.0) {
                    return Err(bad("period must be a positive number of seconds"));
                }
                let values = values
                    .split(';')
                    .map(parse_numbers)
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(|m| bad(&m))?;
                if values.iter().any(|ch| ch.len() != values[0].len()) {
                    return Err(bad("every channel needs the same number of knots"));
                }
                Ok(DisturbanceSpec::Knots { period, values })
            }
            _ => {
                let Some(v) = s.strip_prefix("constant:") else {
                    return Err(bad(
                        "expected none, constant:<w>[,<w>..], random, worst or knots:<period>:<w>,..",
                    ));
                };
                Ok(DisturbanceSpec::Constant(
                    parse_numbers(v).map_err(|m| bad(&m))?,
                ))
            }
        }
    }
}

/// A comma-separated list of finite numbers (a disturbance's values, and every list
/// of numbers the command line takes).
pub fn parse_numbers(v: &str) -> std::result::Result<Vec<f64>, String> {
    let vals = v
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| format!("not a number list ({e})"))?;
    if vals.iter().any(|w| !w.is_finite()) {
        return Err("values must be finite".into());
    }
    Ok(vals)
}

impl fmt::Display for DisturbanceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DisturbanceSpec::None => write!(f, "none"),
            DisturbanceSpec::Random => write!(f, "random"),
            DisturbanceSpec::Worst => write!(f, "worst"),
            DisturbanceSpec::Constant(v) => write!(f, "constant:{}", join(v)),
            DisturbanceSpec::Knots { period, values } => {
                let ch: Vec<String> = values.iter().map(|v| join(v)).collect();
                write!(f, "knots:{period}:{}", ch.join(";"))
            }
        }
    }
}

/// Shortest exact form, so a printed spec replays bit for bit.
fn join(v: &[f64]) -> String {
    let s: Vec<String> = v.iter().map(|x| format!("{x:?}")).collect();
    s.join(",")
}

const SINES: usize = 3;

/// A running disturbance signal for one episode.
#[derive(Clone, Debug)]
pub struct Disturbance {
    spec: DisturbanceSpec,
    w_box: BoxSet,
    constant: [f64; MAX_DISTURBANCES],
    /// per channel: (amplitude, angular frequency, phase) of each sinusoid
    sines: [[(f64, f64, f64); SINES]; MAX_DISTURBANCES],
    /// `L_k` of `|w_k'| <= L_k`; all zero: no bound declared.
    rate_bound: [f64; MAX_DISTURBANCES],
    /// `worst` under a rate bound: the last value and its time.
    last: Option<(f64, [f64; MAX_DISTURBANCES])>,
}

impl Disturbance {
    /// Checks the spec against the system's `W` (a constant must lie in it), takes its
    /// rate bound and seeds the random signal.
    pub fn new(spec: &DisturbanceSpec, system: &System, seed: u64) -> Result<Self> {
        Disturbance::with_bounds(spec, &system.w_box, &system.rate_bound, seed)
    }

    /// [`Disturbance::new`] from `W` and the rate bound `L` (all zero: none).
    pub fn with_bounds(
        spec: &DisturbanceSpec,
        w_box: &BoxSet,
        rate_bound: &[f64; MAX_DISTURBANCES],
        seed: u64,
    ) -> Result<Self> {
        let l = w_box.dim;
        let mut constant = [0.0; MAX_DISTURBANCES];
        if let DisturbanceSpec::Constant(v) = spec {
            let vals: Vec<f64> = match v.len() {
                1 => vec![v[0]; l],
                k if k == l => v.clone(),
                k => {
                    return Err(Error::argument(
                        "disturbance",
                        format!(
                            "constant has {k} values, the scenario has {l} disturbance channels"
                        ),
                    ))
                }
            };
            if !w_box.contains(&vals) {
                return Err(Error::argument(
                    "disturbance",
                    format!(
                        "constant {vals:?} is outside W = [{:?}, {:?}]",
                        w_box.lower(),
                        w_box.upper()
                    ),
                ));
            }
            constant[..l].copy_from_slice(&vals);
        }
        if let DisturbanceSpec::Knots { values, .. } = spec {
            if values.len() != l {
                return Err(Error::argument(
                    "disturbance",
                    format!(
                        "knots has {} channels, the scenario has {l} disturbance channels",
                        values.len()
                    ),
                ));
            }
            for (k, ch) in values.iter().enumerate() {
                if let Some(v) = ch
                    .iter()
                    .find(|v| **v < w_box.lower[k] || **v > w_box.upper[k])
                {
                    return Err(Error::argument(
                        "disturbance",
                        format!(
                            "knot {v} of channel {k} is outside W = [{:?}, {:?}]",
                            w_box.lower(),
                            w_box.upper()
                        ),
                    ));
                }
            }
        }
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut sines = [[(0.0, 0.0, 0.0); SINES]; MAX_DISTURBANCES];
        for (k, ch) in sines.iter_mut().enumerate().take(l) {
            for s in ch.iter_mut() {
                *s = (
                    rng.random_range(0.3..1.0),
                    rng.random_range(0.2..3.0),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
            }
            // |w_k'| <= half the width * sum a w / sum a: slow the sines to the bound.
            let total: f64 = ch.iter().map(|s| s.0).sum();
            let slope =
                0.5 * (w_box.upper[k] - w_box.lower[k]) * ch.iter().map(|s| s.0 * s.1).sum::<f64>()
                    / total;
            if rate_bound[k] > 0.0 && slope > rate_bound[k] {
                let scale = rate_bound[k] / slope;
                ch.iter_mut().for_each(|s| s.1 *= scale);
            }
        }
        Ok(Disturbance {
            spec: spec.clone(),
            w_box: w_box.clone(),
            constant,
            sines,
            rate_bound: *rate_bound,
            last: None,
        })
    }

    /// `w(t)`, for `t` that does not decrease. For `worst`, `worst_case` is called
    /// to get the state-dependent worst `w`.
    pub fn value(
        &mut self,
        t: f64,
        worst_case: impl FnOnce() -> [f64; MAX_DISTURBANCES],
    ) -> [f64; MAX_DISTURBANCES] {
        let l = self.w_box.dim;
        let mut w = [0.0; MAX_DISTURBANCES];
        match self.spec {
            DisturbanceSpec::None => {}
            DisturbanceSpec::Constant(_) => w = self.constant,
            DisturbanceSpec::Worst => {
                w = worst_case();
                if let Some((t0, w0)) = self.last {
                    let dt = (t - t0).max(0.0);
                    for k in 0..l {
                        let step = self.rate_bound[k] * dt;
                        if self.rate_bound[k] > 0.0 {
                            w[k] = w0[k] + (w[k] - w0[k]).clamp(-step, step);
                        }
                    }
                }
                self.last = Some((t, w));
            }
            DisturbanceSpec::Knots { period, ref values } => {
                let s = (t / period).max(0.0);
                for (wk, ch) in w.iter_mut().zip(values) {
                    let i = s.floor() as usize;
                    *wk = match (ch.get(i), ch.get(i + 1)) {
                        (Some(a), Some(b)) => a + (b - a) * (s - i as f64),
                        (Some(a), None) => *a,
                        _ => *ch.last().unwrap_or(&0.0),
                    };
                }
            }
            DisturbanceSpec::Random => {
                for (k, wk) in w.iter_mut().enumerate().take(l) {
                    let (lo, hi) = (self.w_box.lower[k], self.w_box.upper[k]);
                    let total: f64 = self.sines[k].iter().map(|s| s.0).sum();
                    let s: f64 = self.sines[k]
                        .iter()
                        .map(|(a, om, ph)| a * crate::math::sin(om * t + ph))
                        .sum();
                    // s / total lies in [-1, 1], so w stays in W.
                    *wk = 0.5 * (lo + hi) + 0.5 * (hi - lo) * s / total;
                }
            }
        }
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NO_RATE: [f64; MAX_DISTURBANCES] = [0.0; MAX_DISTURBANCES];

    fn w_box() -> BoxSet {
        BoxSet::new(&[-0.1], &[0.1])
    }

    // Under a rate bound `L`, `random` and `worst` change by at most `L dt` per step
    // (the audit's counterexample jumps from +0.1 to -0.1 in one step), and without
    // one `worst` jumps to the worst value at once.
    #[test]
    fn random_and_worst_honour_the_rate_bound() {
        let dt = 0.01;
        let mut rate = NO_RATE;
        rate[0] = 0.5;
        for seed in 0..50 {
            let mut d =
                Disturbance::with_bounds(&DisturbanceSpec::Random, &w_box(), &rate, seed).unwrap();
            let mut prev = d.value(0.0, || unreachable!())[0];
            for k in 1..2000 {
                let w = d.value(k as f64 * dt, || unreachable!())[0];
                assert!(
                    (w - prev).abs() <= 0.5 * dt * (1.0 + 1e-9),
                    "seed {seed} step {k}"
                );
                assert!(w_box().contains(&[w]));
                prev = w;
            }
        }
        let flip = |k: usize| {
            if (k / 37).is_multiple_of(2) {
                0.1
            } else {
                -0.1
            }
        };
        let mut worst =
            Disturbance::with_bounds(&DisturbanceSpec::Worst, &w_box(), &rate, 0).unwrap();
        let mut prev = worst.value(0.0, || [flip(0); MAX_DISTURBANCES])[0];
        assert_eq!(prev, 0.1);
        let mut turned_at_the_bound = 0;
        for k in 1..500 {
            let w = worst.value(k as f64 * dt, || [flip(k); MAX_DISTURBANCES])[0];
            let step = (w - prev).abs();
            assert!(step <= 0.5 * dt * (1.0 + 1e-9) + 1e-15, "step {k}: {step}");
            turned_at_the_bound += (step > 0.5 * dt * 0.999) as usize;
            prev = w;
        }
        assert!(turned_at_the_bound > 100, "{turned_at_the_bound}");
        let mut free =
            Disturbance::with_bounds(&DisturbanceSpec::Worst, &w_box(), &NO_RATE, 0).unwrap();
        assert_eq!(free.value(0.0, || [0.1; MAX_DISTURBANCES])[0], 0.1);
        assert_eq!(free.value(dt, || [-0.1; MAX_DISTURBANCES])[0], -0.1);
    }

    #[test]
    fn knots_interpolate_hold_and_replay_through_their_text() {
        let spec: DisturbanceSpec = "knots:0.5:0.1,-0.1,0.05".parse().unwrap();
        assert_eq!(spec.to_string().parse::<DisturbanceSpec>().unwrap(), spec);
        let mut d = Disturbance::with_bounds(&spec, &w_box(), &NO_RATE, 0).unwrap();
        let mut at = |t: f64| d.value(t, || unreachable!())[0];
        assert_eq!(at(0.0), 0.1);
        assert!((at(0.25) - 0.0).abs() < 1e-15);
        assert!((at(0.75) - -0.025).abs() < 1e-15);
        assert_eq!(at(7.0), 0.05);
    }

    #[test]
    fn bad_knots_are_refused_with_the_reason() {
        for (text, why) in [
            ("knots:0:0.1", "positive"),
            ("knots:-1:0.1", "positive"),
            ("knots:0.5", "expected knots"),
            ("knots:0.5:", "not a number"),
            ("knots:0.5:0.1,nan", "finite"),
            ("knots:0.5:0.1;0.1,0.1", "same number"),
        ] {
            let e = text.parse::<DisturbanceSpec>().unwrap_err().to_string();
            assert!(e.contains(why) && e.contains("disturbance"), "{text}: {e}");
        }
        let outside: DisturbanceSpec = "knots:0.5:0.1,0.2".parse().unwrap();
        let e = Disturbance::with_bounds(&outside, &w_box(), &NO_RATE, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("outside W"), "{e}");
        let two: DisturbanceSpec = "knots:0.5:0.1;0.1".parse().unwrap();
        let e = Disturbance::with_bounds(&two, &w_box(), &NO_RATE, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("2 channels"), "{e}");
    }
}
