//! The certificate's interval bounds take cbfd's `f64` `sin`, `cos`, `tanh`, `exp`,
//! `ln` and `atan` (`cbfd_core::math`, the `libm` crate) to lie within 4 ulps of the
//! exact value, and `f32` `tanh`
//! (the network kernel's) within 2 ulps (`core/src/interval.rs`, `core/src/nn.rs`).
//! This measures that on the machine that runs the tests, against values correctly
//! rounded from 192-bit arithmetic (astro-float): 1.15 * 10^6 arguments, 250 000
//! for each of `sin`, `cos`, `tanh` and `tanhf` and 50 000 for each of the others.

use astro_float::{BigFloat, Consts, RoundingMode};
use cbfd_core::math;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

const PRECISION: usize = 192;
const RM: RoundingMode = RoundingMode::ToEven;

/// The unit in the last place of `v` (of its binade; the smallest subnormal at 0).
fn ulp64(v: f64) -> f64 {
    let a = v.abs();
    if a < f64::MIN_POSITIVE {
        return f64::from_bits(1);
    }
    let up = f64::from_bits(a.to_bits() + 1);
    up - a
}

fn ulp32(v: f32) -> f32 {
    let a = v.abs();
    if a < f32::MIN_POSITIVE {
        return f32::from_bits(1);
    }
    f32::from_bits(a.to_bits() + 1) - a
}

/// The largest error among `args`, in ulps of the computed value, as the largest of
/// the thresholds `[0.5, 1, 2, 4, 8]` it exceeds (0 when it exceeds none); and the
/// worst argument (the first of the largest). Chunks of arguments run on every core.
fn worst_ulps(
    args: &[f64],
    computed: impl Fn(f64) -> (f64, f64) + Sync,
    exact: impl Fn(f64, &mut Consts) -> BigFloat + Sync,
) -> (f64, f64) {
    use rayon::prelude::*;
    let chunk_worst = |chunk: &[f64]| {
        let mut cc = Consts::new().expect("constants cache");
        let mut worst = (0.0, f64::NAN);
        for x in chunk {
            let (value, ulp) = computed(*x);
            let reference = exact(*x, &mut cc);
            let error = BigFloat::from_f64(value, PRECISION).sub(&reference, PRECISION, RM);
            for t in [8.0, 4.0, 2.0, 1.0, 0.5] {
                if t <= worst.0 {
                    break;
                }
                let allowance = BigFloat::from_f64(t * ulp, PRECISION);
                if error.abs_cmp(&allowance) == Some(1) {
                    worst = (t, *x);
                    break;
                }
            }
        }
        worst
    };
    let per_chunk: Vec<(f64, f64)> = args.par_chunks(8192).map(chunk_worst).collect();
    // The first chunk with the largest threshold, as one pass in order would find.
    per_chunk.into_iter().fold(
        (0.0, f64::NAN),
        |best, w| if w.0 > best.0 { w } else { best },
    )
}

fn big(x: f64) -> BigFloat {
    BigFloat::from_f64(x, PRECISION)
}

fn arguments(count: usize, lo: f64, hi: f64, seed: u64) -> Vec<f64> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..count).map(|_| rng.random_range(lo..hi)).collect()
}

#[test]
fn libm_is_within_the_ulps_the_bounds_assume() {
    let count = 250_000;
    // sin and cos also next to their zeros and crests, where relative error is hardest.
    let mut trig = arguments(count - 10_000, -50.0, 50.0, 1);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
    for _ in 0..10_000 {
        let k = rng.random_range(-30..30) as f64;
        trig.push(k * std::f64::consts::FRAC_PI_2 + rng.random_range(-1e-6..1e-6));
    }
    let hyperbolic = arguments(count, -20.0, 20.0, 3);
    let f64_of = |f: fn(f64) -> f64| move |x: f64| (f(x), ulp64(f(x)));
    let cases: Vec<(&str, f64, (f64, f64))> = vec![
        (
            "sin",
            4.0,
            worst_ulps(&trig, f64_of(math::sin), |x, cc| {
                big(x).sin(PRECISION, RM, cc)
            }),
        ),
        (
            "cos",
            4.0,
            worst_ulps(&trig, f64_of(math::cos), |x, cc| {
                big(x).cos(PRECISION, RM, cc)
            }),
        ),
        (
            "tanh",
            4.0,
            worst_ulps(&hyperbolic, f64_of(math::tanh), |x, cc| {
                big(x).tanh(PRECISION, RM, cc)
            }),
        ),
        (
            "tanhf",
            2.0,
            worst_ulps(
                &hyperbolic,
                |x| {
                    let t = math::tanhf(x as f32);
                    (t as f64, ulp32(t) as f64)
                },
                // The exact value at the f32 argument the kernel sees.
                |x, cc| big(x as f32 as f64).tanh(PRECISION, RM, cc),
            ),
        ),
        (
            "exp",
            4.0,
            worst_ulps(
                &arguments(50_000, -700.0, 700.0, 4),
                f64_of(math::exp),
                |x, cc| big(x).exp(PRECISION, RM, cc),
            ),
        ),
        (
            "ln",
            4.0,
            worst_ulps(
                &arguments(50_000, 1e-300, 1e3, 5),
                f64_of(math::ln),
                |x, cc| big(x).ln(PRECISION, RM, cc),
            ),
        ),
        (
            "atan",
            4.0,
            worst_ulps(
                &arguments(50_000, -1e3, 1e3, 6),
                f64_of(math::atan),
                |x, cc| big(x).atan(PRECISION, RM, cc),
            ),
        ),
    ];
    for (name, allowed, (worst, at)) in &cases {
        if *worst == 0.0 {
            println!("{name}: within half an ulp everywhere");
        } else {
            println!("{name}: largest error above {worst} ulps, at {at}");
        }
        assert!(
            worst < allowed,
            "{name} is more than {allowed} ulps off at {at} (over {worst})"
        );
    }
}

// The JIT computes a sine and a cosine of one argument with one `sin_cos` call: it
// must give the bits of the two calls the interpreter makes.
#[test]
fn sin_cos_is_sin_and_cos_bit_for_bit() {
    use cbfd_core::math::{cos, sin, sin_cos};
    let mut xs = arguments(300_000, -10.0, 10.0, 41);
    xs.extend(arguments(100_000, -1e-7, 1e-7, 42));
    xs.extend(arguments(100_000, -1e12, 1e12, 43));
    xs.extend([
        0.0,
        -0.0,
        f64::MIN_POSITIVE,
        5e-324,
        std::f64::consts::FRAC_PI_4,
        1e300,
        -1e300,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NAN,
    ]);
    for x in xs {
        let (s, c) = sin_cos(x);
        let same = |a: f64, b: f64| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        assert!(same(s, sin(x)) && same(c, cos(x)), "at {x:e}: {s}, {c}");
    }
}
