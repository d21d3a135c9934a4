//! Disturbance signals `w(t)` within the box `W`: the generators of `cbfd simulate`
//! and the plant.

use crate::error::{Error, Result};
use crate::limits::MAX_DISTURBANCES;
use crate::system::BoxSet;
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
    /// `random`: a smooth, bounded, Lipschitz signal (a sum of sinusoids), seeded.
    Random,
    /// `worst`: at each step the `w` in `W` that minimizes the smallest `psi_m` over
    /// the barriers at the applied `u` ([`crate::model::Model::worst_disturbance`]).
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
}

impl Disturbance {
    /// Checks the spec against `W` (a constant must lie in it) and seeds the random signal.
    pub fn new(spec: &DisturbanceSpec, w_box: &BoxSet, seed: u64) -> Result<Self> {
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
        for ch in sines.iter_mut().take(l) {
            for s in ch.iter_mut() {
                *s = (
                    rng.random_range(0.3..1.0),
                    rng.random_range(0.2..3.0),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
            }
        }
        Ok(Disturbance {
            spec: spec.clone(),
            w_box: w_box.clone(),
            constant,
            sines,
        })
    }

    /// `w(t)`. For `worst`, `worst_case` is called to get the state-dependent worst `w`.
    pub fn value(
        &self,
        t: f64,
        worst_case: impl FnOnce() -> [f64; MAX_DISTURBANCES],
    ) -> [f64; MAX_DISTURBANCES] {
        let l = self.w_box.dim;
        let mut w = [0.0; MAX_DISTURBANCES];
        match self.spec {
            DisturbanceSpec::None => {}
            DisturbanceSpec::Constant(_) => w = self.constant,
            DisturbanceSpec::Worst => w = worst_case(),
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
                        .map(|(a, om, ph)| a * (om * t + ph).sin())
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

    fn w_box() -> BoxSet {
        BoxSet::new(&[-0.1], &[0.1])
    }

    #[test]
    fn knots_interpolate_hold_and_replay_through_their_text() {
        let spec: DisturbanceSpec = "knots:0.5:0.1,-0.1,0.05".parse().unwrap();
        assert_eq!(spec.to_string().parse::<DisturbanceSpec>().unwrap(), spec);
        let d = Disturbance::new(&spec, &w_box(), 0).unwrap();
        let at = |t: f64| d.value(t, || unreachable!())[0];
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
        let e = Disturbance::new(&outside, &w_box(), 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("outside W"), "{e}");
        let two: DisturbanceSpec = "knots:0.5:0.1;0.1".parse().unwrap();
        let e = Disturbance::new(&two, &w_box(), 0).unwrap_err().to_string();
        assert!(e.contains("2 channels"), "{e}");
    }
}
