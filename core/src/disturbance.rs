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
    /// `worst`: at each step the `w` in `W` that minimizes the most active barrier's `psi_m`.
    Worst,
}

impl FromStr for DisturbanceSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |m: &str| Error::argument("--disturbance", format!("`{s}`: {m}"));
        match s {
            "none" => Ok(DisturbanceSpec::None),
            "random" => Ok(DisturbanceSpec::Random),
            "worst" => Ok(DisturbanceSpec::Worst),
            _ => {
                let Some(v) = s.strip_prefix("constant:") else {
                    return Err(bad("expected none, constant:<w>[,<w>..], random or worst"));
                };
                let vals = v
                    .split(',')
                    .map(|t| t.trim().parse::<f64>())
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(|e| bad(&format!("not a number list ({e})")))?;
                if vals.iter().any(|w| !w.is_finite()) {
                    return Err(bad("values must be finite"));
                }
                Ok(DisturbanceSpec::Constant(vals))
            }
        }
    }
}

impl fmt::Display for DisturbanceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DisturbanceSpec::None => write!(f, "none"),
            DisturbanceSpec::Random => write!(f, "random"),
            DisturbanceSpec::Worst => write!(f, "worst"),
            DisturbanceSpec::Constant(v) => {
                let s: Vec<String> = v.iter().map(|x| x.to_string()).collect();
                write!(f, "constant:{}", s.join(","))
            }
        }
    }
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
                        "--disturbance",
                        format!(
                            "constant has {k} values, the scenario has {l} disturbance channels"
                        ),
                    ))
                }
            };
            if !w_box.contains(&vals) {
                return Err(Error::argument(
                    "--disturbance",
                    format!(
                        "constant {vals:?} is outside W = [{:?}, {:?}]",
                        w_box.lower(),
                        w_box.upper()
                    ),
                ));
            }
            constant[..l].copy_from_slice(&vals);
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

    pub fn spec(&self) -> &DisturbanceSpec {
        &self.spec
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
