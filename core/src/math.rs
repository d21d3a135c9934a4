//! The transcendental functions of cbfd's arithmetic: the `libm` crate (Rust's port
//! of musl's libm), pure `f64`/`f32` arithmetic compiled like the rest of cbfd, so
//! the same bits on every CPU. The platform's libm does not give that: glibc picks
//! FMA variants of `sin`, `cos`, `tanh`, `exp`, `pow` and `atan2` at run time, and
//! on one x86-64 host 2 * 10^6 arguments give other bits with
//! `GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA` than without
//! (`tests/kernel.rs` holds cbfd's episodes the same either way). `sqrt`, `abs`,
//! `min`, `max` and `powi` (repeated products) are exact or correctly rounded
//! everywhere and stay as they are.
//!
//! The certificate's intervals widen these by a few ulps; `core/tests/libm.rs`
//! measures their errors against correctly rounded values.

use crate::expr::{Func1, Func2};
use num_dual::DualNum;
use std::any::TypeId;

pub fn sin(x: f64) -> f64 {
    libm::sin(x)
}
pub fn cos(x: f64) -> f64 {
    libm::cos(x)
}
pub fn sin_cos(x: f64) -> (f64, f64) {
    libm::sincos(x)
}
pub fn tan(x: f64) -> f64 {
    libm::tan(x)
}
pub fn exp(x: f64) -> f64 {
    libm::exp(x)
}
pub fn ln(x: f64) -> f64 {
    libm::log(x)
}
pub fn tanh(x: f64) -> f64 {
    libm::tanh(x)
}
pub fn atan(x: f64) -> f64 {
    libm::atan(x)
}
pub fn atan2(y: f64, x: f64) -> f64 {
    libm::atan2(y, x)
}
pub fn powf(x: f64, y: f64) -> f64 {
    libm::pow(x, y)
}
/// The network kernel's `tanh`.
pub fn tanhf(x: f32) -> f32 {
    libm::tanhf(x)
}

/// Whether `D` is `f64` itself (not a dual number): then the value is computed here.
/// Dual numbers, used for derivatives in checks, take num-dual's (the platform's).
fn is_f64<D: 'static>() -> bool {
    TypeId::of::<D>() == TypeId::of::<f64>()
}

/// `f(a)` for the functions computed here; `None` for the others (exact ones).
pub(crate) fn call1<D: DualNum<Primitive = f64> + 'static>(f: Func1, a: &D) -> Option<D> {
    if !is_f64::<D>() {
        return None;
    }
    let x = a.re();
    let v = match f {
        Func1::Sin => sin(x),
        Func1::Cos => cos(x),
        Func1::Tan => tan(x),
        Func1::Exp => exp(x),
        Func1::Ln => ln(x),
        Func1::Tanh => tanh(x),
        Func1::Sqrt | Func1::Abs | Func1::Wrap => return None,
    };
    Some(D::from(v))
}

/// `atan2(a, b)` here for `f64`; `None` for duals and the exact functions.
pub(crate) fn call2<D: DualNum<Primitive = f64> + 'static>(f: Func2, a: &D, b: &D) -> Option<D> {
    match f {
        Func2::Atan2 if is_f64::<D>() => Some(D::from(atan2(a.re(), b.re()))),
        _ => None,
    }
}

/// `a^c` here for `f64`; num-dual's for duals.
pub(crate) fn powf_d<D: DualNum<Primitive = f64> + 'static>(a: D, c: f64) -> D {
    if is_f64::<D>() {
        D::from(powf(a.re(), c))
    } else {
        a.powf(c)
    }
}

/// `a^b` here for `f64`; num-dual's for duals.
pub(crate) fn pow_d<D: DualNum<Primitive = f64> + 'static>(a: D, b: D) -> D {
    if is_f64::<D>() {
        D::from(powf(a.re(), b.re()))
    } else {
        a.powd(b)
    }
}

/// `(sin a, cos a)` here for `f64`; num-dual's for duals.
pub(crate) fn sin_cos_d<D: DualNum<Primitive = f64> + 'static>(a: &D) -> (D, D) {
    if is_f64::<D>() {
        let (s, c) = sin_cos(a.re());
        (D::from(s), D::from(c))
    } else {
        a.sin_cos()
    }
}
