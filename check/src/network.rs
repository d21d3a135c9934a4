//! The control the deployed `f32` kernel computes over a box, by plain interval
//! propagation that follows the kernel operation by operation: each `f32` operation's
//! exact result over the operands' ranges, rounded outward to the `f32` grid. Rounding
//! to nearest is monotone, so the `f32` result of any operands in the ranges lies in
//! the rounded range, with a fused multiply-add or without (the exact product's range
//! lies inside its `f32`-rounded one). The order is the kernel's: per output, the bias,
//! then the inputs in order.

use crate::enclosure::{add_directed, Enclosure};
use cbfd_core::expr::{Func1, Func2, Op, Program};
use cbfd_core::nn::{Activation, FeatureMap, Mlp};
use cbfd_core::symbolic::Scalar;

/// Ulps of `f32` that `libm::tanhf` (the kernel's `tanh`) may be off by, doubled.
const TANHF_ULPS: u32 = 4;

/// The largest `f32` at or below `v` (as `f64`).
fn f32_below(v: f64) -> f64 {
    let f = v as f32;
    if f as f64 > v {
        f.next_down() as f64
    } else {
        f as f64
    }
}

fn f32_above(v: f64) -> f64 {
    let f = v as f32;
    if (f as f64) < v {
        f.next_up() as f64
    } else {
        f as f64
    }
}

/// The range rounded outward to `f32`: it holds the `f32` rounding of every value in it.
fn to_f32(e: Enclosure) -> Enclosure {
    if e.nan {
        return e;
    }
    Enclosure::new(f32_below(e.lo), f32_above(e.hi))
}

fn f32_ulps_out(e: Enclosure, ulps: u32) -> Enclosure {
    if e.nan {
        return e;
    }
    let (mut lo, mut hi) = (e.lo as f32, e.hi as f32);
    for _ in 0..ulps {
        lo = lo.next_down();
        hi = hi.next_up();
    }
    Enclosure::new(lo as f64, hi as f64)
}

/// `w a` for a range `a` whose ends are `f32` values: the product of two `f32` values
/// (24-bit significands, exponents well inside `f64`'s range) is exact in `f64`.
fn f32_product(w: f32, a: Enclosure) -> Enclosure {
    if a.nan || !a.lo.is_finite() || !a.hi.is_finite() {
        return Enclosure::point(w as f64).times(a);
    }
    debug_assert!(a.lo as f32 as f64 == a.lo && a.hi as f32 as f64 == a.hi);
    let w = w as f64;
    Enclosure::new(w * a.lo, w * a.hi)
}

/// The kernel's `b + w . a` over ranges `a` with finite `f32` ends: the same steps as
/// [`f32_product`], [`to_f32`] and [`Enclosure::plus`] on the ends alone (the hot loop
/// of the check).
fn dot_finite(b: f32, w: &[f32], a: &[Enclosure]) -> Enclosure {
    let (mut lo, mut hi) = (b as f64, b as f64);
    for (w, a) in w.iter().zip(a) {
        let w = *w as f64;
        // Exact: both are f32 values.
        let (p_lo, p_hi) = if w >= 0.0 {
            (w * a.lo, w * a.hi)
        } else {
            (w * a.hi, w * a.lo)
        };
        lo = f32_below(add_directed(lo, f32_below(p_lo), false));
        hi = f32_above(add_directed(hi, f32_above(p_hi), true));
    }
    Enclosure::new(lo, hi)
}

/// A postfix program over enclosures, in the order the kernel's `f64` evaluation runs
/// it (each operation's enclosure holds the kernel's rounded result too).
pub fn program(p: &Program, x: &[Enclosure]) -> Enclosure {
    let mut stack: Vec<Enclosure> = Vec::new();
    let top = |s: &mut Vec<Enclosure>| s.pop().unwrap_or(Enclosure::new(f64::NAN, 0.0));
    for op in p.ops() {
        let v = match *op {
            Op::Const(c) => Enclosure::point(c),
            Op::Var(i) => x[i],
            Op::Neg => top(&mut stack).negated(),
            Op::PowI(n) => top(&mut stack).power(n),
            Op::PowF(c) => Scalar::powf(top(&mut stack), c),
            Op::Call1(f) => top(&mut stack).call1(f),
            Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Pow | Op::Call2(_) => {
                let b = top(&mut stack);
                let a = top(&mut stack);
                match *op {
                    Op::Add => a.plus(b),
                    Op::Sub => a.minus(b),
                    Op::Mul => a.times(b),
                    Op::Div => a.divided_by(b),
                    Op::Pow => a.pow(b),
                    Op::Call2(f) => a.call2(f, b),
                    _ => Enclosure::new(f64::NAN, 0.0),
                }
            }
        };
        stack.push(v);
    }
    let v = top(&mut stack);
    if stack.is_empty() {
        v
    } else {
        Enclosure::new(f64::NAN, 0.0)
    }
}

/// The features the kernel feeds the network, each rounded to `f32`.
fn features(map: &FeatureMap, x: &[Enclosure]) -> Vec<Enclosure> {
    let exact = match map {
        FeatureMap::Unicycle => vec![x[0], x[1], x[2].call1(Func1::Sin), x[2].call1(Func1::Cos)],
        FeatureMap::Identity { n } => x[..*n].to_vec(),
        FeatureMap::Expr { programs, .. } => programs.iter().map(|p| program(p, x)).collect(),
    };
    exact.into_iter().map(to_f32).collect()
}

/// Contains [`Mlp::forward`] at every state of the box `x`.
pub fn control(mlp: &Mlp, x: &[Enclosure]) -> Vec<Enclosure> {
    let f32_point = |v: f32| Enclosure::point(v as f64);
    let mut a: Vec<Enclosure> = features(&mlp.features, x)
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            let centred = to_f32(v.minus(f32_point(mlp.in_mean[i])));
            to_f32(centred.divided_by(f32_point(mlp.in_std[i])))
        })
        .collect();
    let last = mlp.layers.len() - 1;
    for (k, layer) in mlp.layers.iter().enumerate() {
        let mut next = Vec::with_capacity(layer.out);
        let finite = a
            .iter()
            .all(|e| !e.nan && e.lo.is_finite() && e.hi.is_finite());
        for o in 0..layer.out {
            let row = &layer.w[o * layer.inp..(o + 1) * layer.inp];
            let acc = if finite {
                dot_finite(layer.b[o], row, &a)
            } else {
                let mut acc = f32_point(layer.b[o]);
                for (w, ai) in row.iter().zip(&a) {
                    let product = to_f32(f32_product(*w, *ai));
                    acc = to_f32(acc.plus(product));
                }
                acc
            };
            next.push(if k == last {
                acc
            } else {
                match mlp.activation {
                    Activation::Relu => acc.max(Enclosure::point(0.0)),
                    Activation::Tanh => {
                        let t = f32_ulps_out(to_f32(acc.tanh()), TANHF_ULPS);
                        t.max(Enclosure::point(-1.0)).min(Enclosure::point(1.0))
                    }
                }
            });
        }
        a = next;
    }
    a.iter()
        .enumerate()
        .map(|(j, y)| {
            let scaled = to_f32(y.times(f32_point(mlp.out_std[j])));
            let v = to_f32(scaled.plus(f32_point(mlp.out_mean[j])));
            match (&mlp.u_lower, &mlp.u_upper) {
                (Some(lo), Some(hi)) => v
                    .call2(Func2::Max, f32_point(lo[j]))
                    .call2(Func2::Min, f32_point(hi[j])),
                _ => v,
            }
        })
        .collect()
}
