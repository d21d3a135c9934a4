//! Closed intervals with outward rounding: every operation returns an interval that
//! contains the exact result for every point of its operands. The endpoints of `+ - *
//! /` are rounded to nearest and then moved one ulp outward (a correctly rounded result
//! is within half an ulp of the exact one); the library functions (`sin`, `exp`, ..),
//! which are not correctly rounded, are moved out by a few ulps and a tiny absolute
//! amount. Used to bound the robust rows and the network over a box of states
//! ([`crate::certify`]); a [`crate::symbolic::Tape`] evaluates over it unchanged.

use crate::expr::{Func1, Func2};
use crate::math;
use crate::symbolic::Scalar;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// `[lo, hi]` with `lo <= hi`, or [`Interval::NAN`]: the value may be NaN. An
/// operation that has no meaning at some point of its operands (`ln` or `sqrt` of a
/// negative number, `inf - inf`, `0 / 0`, `sin` of an infinity) gives `NAN`, and
/// every operation on `NAN` gives `NAN` again: a NaN is never absorbed into a
/// finite interval (`tanh`, `exp`, `abs`, `clamp`, `min`, `x * 0` of a NaN are NaN in
/// `f64` too). Both ends are NaN, so every test on it (`lo >= 0`, `hi < 0`) fails
/// and nothing that reads it is verified, dropped or proven infeasible.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

/// Ulps a library function may be off (glibc's are within 1 or 2).
const LIBM_ULPS: usize = 4;

/// Beyond this magnitude `sin` and `cos` are bounded by `[-1, 1]` (see `sin_of`).
pub const SIN_CREST_LIMIT: f64 = 8_388_608.0;

fn down(v: f64, ulps: usize) -> f64 {
    let mut v = v;
    for _ in 0..ulps {
        v = v.next_down();
    }
    v
}

fn up(v: f64, ulps: usize) -> f64 {
    let mut v = v;
    for _ in 0..ulps {
        v = v.next_up();
    }
    v
}

/// The enclosure of `b + sum_i w_i a_i` (points `b`, `w_i`; intervals `a_i`) from
/// sums accumulated in plain round-to-nearest `f64`, in midpoint-radius form, for the
/// network's innermost loops: with `a_i` within `m_i +- r_i` ([`Interval::mid_rad`]),
/// the caller sums `mid = b + sum w_i m_i`, `rad = sum |w_i| r_i` and
/// `mag = |b| + sum |w_i| |m_i|` (`terms` summands each, `b` one of them, in any
/// order), and the sum lies in `[mid - rad, mid + rad]` moved out by a bound of all the
/// rounding. A sum of `k` products, in any order, is within `gamma_k` times the sum
/// of their magnitudes of the exact one (Higham 2002, eq. 3.5), plus `2^-1074` a
/// product for underflow; `mag + rad` bounds those magnitudes for `mid` and `rad`
/// together, and is itself at most `gamma_k` below its exact value (a nonnegative
/// sum). With `gamma_k <= 1.01 k u` while `k u < 1e-3`, twice `(k + 1) u (mag + rad)`
/// covers both sums, the rounding of `rad + err` and the bound's own operations; one
/// outward step of each end covers its last operation. A NaN or an infinity anywhere
/// gives `None`, and the caller takes [`Interval`]'s own operations, which define
/// those cases.
#[inline]
pub fn sum_enclosure(mid: f64, rad: f64, mag: f64, terms: usize) -> Option<Interval> {
    if !(mid.is_finite() && rad.is_finite() && mag.is_finite()) {
        return None;
    }
    let k = (terms + 1) as f64;
    let err = 2.0 * k * (F64_U * (mag + rad) + 2.0 * F64_SUBNORMAL);
    let r = rad + err;
    Some(Interval::outward(mid - r, mid + r, 1))
}

/// The unit roundoff of `f64`.
const F64_U: f64 = f64::EPSILON / 2.0;
/// The smallest positive subnormal `f64`, `2^-1074`.
const F64_SUBNORMAL: f64 = f64::from_bits(1);

impl Interval {
    pub const ENTIRE: Interval = Interval {
        lo: f64::NEG_INFINITY,
        hi: f64::INFINITY,
    };

    /// The value may be NaN at some point: no bound holds.
    pub const NAN: Interval = Interval {
        lo: f64::NAN,
        hi: f64::NAN,
    };

    /// Whether the value may be NaN at some point of the operands.
    pub fn is_nan(&self) -> bool {
        self.lo.is_nan() || self.hi.is_nan()
    }

    /// `[lo, hi]`; a NaN end (or ends out of order, which only a NaN upstream can
    /// make) gives [`Interval::NAN`].
    pub fn new(lo: f64, hi: f64) -> Interval {
        if lo <= hi {
            Interval { lo, hi }
        } else {
            Interval::NAN
        }
    }

    /// The point `v`; NaN gives [`Interval::NAN`].
    pub fn point(v: f64) -> Interval {
        Interval::new(v, v)
    }

    /// The smallest interval holding every candidate; any NaN gives `NAN`
    /// (`f64::min` and `f64::max` would drop it).
    fn hull_of(candidates: &[f64]) -> Interval {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for c in candidates {
            if c.is_nan() {
                return Interval::NAN;
            }
            lo = lo.min(*c);
            hi = hi.max(*c);
        }
        Interval::new(lo, hi)
    }

    pub fn contains(&self, v: f64) -> bool {
        self.lo <= v && v <= self.hi
    }

    pub fn width(&self) -> f64 {
        self.hi - self.lo
    }

    pub fn mid(&self) -> f64 {
        0.5 * (self.lo + self.hi)
    }

    /// The largest magnitude in the interval.
    pub fn mag(&self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    /// `(m, r)` with the interval inside `[m - r, m + r]`, `m` its rounded midpoint;
    /// NaN or infinite parts where the interval is NaN or has an infinite end.
    #[inline]
    pub fn mid_rad(&self) -> (f64, f64) {
        let m = 0.5 * (self.lo + self.hi);
        // Rounded up by one step: `m - lo` and `hi - m` are rounded to nearest.
        let r = (m - self.lo).max(self.hi - m).next_up();
        (m, if self.is_nan() { f64::NAN } else { r })
    }

    fn outward(lo: f64, hi: f64, ulps: usize) -> Interval {
        if lo.is_nan() || hi.is_nan() || lo > hi {
            return Interval::NAN;
        }
        Interval {
            lo: down(lo, ulps),
            hi: up(hi, ulps),
        }
    }

    /// `self * [w, w]`, bit for bit, with two products instead of four (the network's
    /// bounds multiply by weights in their innermost loops).
    #[inline]
    pub fn scale(&self, w: f64) -> Interval {
        if self.is_nan() || w.is_nan() {
            return Interval::NAN;
        }
        // As in `mul`: a zero factor gives an exact 0, also against an infinity.
        let p = |x: f64| if x == 0.0 || w == 0.0 { 0.0 } else { x * w };
        let (a, b) = (p(self.lo), p(self.hi));
        Interval::outward(a.min(b), a.max(b), 1)
    }

    /// Widened by `r` on both sides (rounded outward).
    pub fn widen(&self, r: f64) -> Interval {
        Interval::outward(self.lo - r, self.hi + r, 1)
    }

    /// The meet of two enclosures of the same values: `self` when either may be NaN
    /// (a NaN `self` stays NaN; a NaN `o` proves nothing) or when they do not meet
    /// (which only an enclosure that is not one can make).
    pub fn tightened_by(&self, o: Interval) -> Interval {
        if self.is_nan() || o.is_nan() {
            return *self;
        }
        let (lo, hi) = (self.lo.max(o.lo), self.hi.min(o.hi));
        if lo <= hi {
            Interval { lo, hi }
        } else {
            *self
        }
    }

    pub fn hull(&self, o: &Interval) -> Interval {
        Interval::hull_of(&[self.lo, self.hi, o.lo, o.hi])
    }

    pub fn abs(&self) -> Interval {
        if self.is_nan() {
            Interval::NAN
        } else if self.lo >= 0.0 {
            *self
        } else if self.hi <= 0.0 {
            Interval::new(-self.hi, -self.lo)
        } else {
            Interval::new(0.0, self.mag())
        }
    }

    pub fn min(&self, o: &Interval) -> Interval {
        let lo = Interval::hull_of(&[self.lo, o.lo]).lo;
        let hi = Interval::hull_of(&[self.hi, o.hi]).lo;
        Interval::new(lo, hi)
    }

    pub fn max(&self, o: &Interval) -> Interval {
        let lo = Interval::hull_of(&[self.lo, o.lo]).hi;
        let hi = Interval::hull_of(&[self.hi, o.hi]).hi;
        Interval::new(lo, hi)
    }

    /// Clamped into `[lo, hi]` (`lo <= hi`, not NaN).
    pub fn clamp(&self, lo: f64, hi: f64) -> Interval {
        // `f64::clamp` of a NaN is NaN: so is this.
        if self.is_nan() || lo.is_nan() || hi.is_nan() || lo > hi {
            return Interval::NAN;
        }
        Interval::new(self.lo.clamp(lo, hi), self.hi.clamp(lo, hi))
    }

    /// A monotone library function: its values at the ends, moved out.
    fn monotone(&self, f: impl Fn(f64) -> f64, increasing: bool) -> Interval {
        let (a, b) = (f(self.lo), f(self.hi));
        let (lo, hi) = if increasing { (a, b) } else { (b, a) };
        Interval::outward(lo, hi, LIBM_ULPS).widen(f64::MIN_POSITIVE)
    }

    /// Where `f` is defined on `[lo, ..)` only: the whole line when the interval
    /// reaches below `lo` (the value is NaN there).
    fn defined_from(&self, lo: f64) -> bool {
        self.lo >= lo
    }

    /// `sin` over the interval: the ends, and +-1 where a crest or trough lies inside.
    ///
    /// The crest test computes `phase + k TAU` in `f64`, which is off the true crest
    /// by at most `|k| |TAU - 2 pi| + 2 ulp(|x|)` (and `k` may come out one too high
    /// when the crest is within that distance of `lo`). A crest missed by `d` leaves
    /// the end value `>= 1 - d^2 / 2`, inside the absolute slack of `1e-15` as long as
    /// `d < 4.4e-8`. Below `|x| = 2^23` the position error is at most
    /// `1.4e6 * 4.5e-16 + 2 * 2^-29 < 4.4e-9`, so no crest is lost; beyond it the
    /// bound is `[-1, 1]`.
    fn sin_of(&self) -> Interval {
        // sin of an infinity (or of a NaN) is NaN.
        if !(self.lo.is_finite() && self.hi.is_finite()) {
            return Interval::NAN;
        }
        if self.width() >= TAU || self.mag() >= SIN_CREST_LIMIT {
            return Interval::new(-1.0, 1.0);
        }
        let (a, b) = (math::sin(self.lo), math::sin(self.hi));
        let (mut lo, mut hi) = (a.min(b), a.max(b));
        // Crests at pi/2 + 2 k pi, troughs at -pi/2 + 2 k pi.
        let has = |phase: f64| {
            let k = ((self.lo - phase) / TAU).ceil();
            phase + k * TAU <= self.hi
        };
        if has(FRAC_PI_2) {
            hi = 1.0;
        }
        if has(-FRAC_PI_2) {
            lo = -1.0;
        }
        // Absolute slack: `cos` comes here shifted by a rounded pi/2.
        Interval::outward(lo, hi, LIBM_ULPS)
            .widen(1e-15)
            .clamp(-1.0, 1.0)
    }
}

impl Scalar for Interval {
    fn constant(c: f64) -> Self {
        Interval::point(c)
    }
    fn neg(self) -> Self {
        Interval::new(-self.hi, -self.lo)
    }
    fn add(self, b: Self) -> Self {
        Interval::outward(self.lo + b.lo, self.hi + b.hi, 1)
    }
    fn sub(self, b: Self) -> Self {
        Interval::outward(self.lo - b.hi, self.hi - b.lo, 1)
    }
    fn mul(self, b: Self) -> Self {
        // 0 * inf is taken as 0: the exact product of a zero and any finite number.
        // A NaN factor stays NaN, also against 0 (as `f64` computes it).
        if self.is_nan() || b.is_nan() {
            return Interval::NAN;
        }
        let p = |x: f64, y: f64| if x == 0.0 || y == 0.0 { 0.0 } else { x * y };
        let c = Interval::hull_of(&[
            p(self.lo, b.lo),
            p(self.lo, b.hi),
            p(self.hi, b.lo),
            p(self.hi, b.hi),
        ]);
        Interval::outward(c.lo, c.hi, 1)
    }
    fn div(self, b: Self) -> Self {
        if self.is_nan() || b.is_nan() {
            return Interval::NAN;
        }
        if b.lo <= 0.0 && b.hi >= 0.0 {
            // `0 / 0` is NaN; any other quotient by a divisor around 0 is some number
            // or an infinity.
            return if self.contains(0.0) {
                Interval::NAN
            } else {
                Interval::ENTIRE
            };
        }
        // `inf / inf` is NaN: the whole line.
        let c = Interval::hull_of(&[
            self.lo / b.lo,
            self.lo / b.hi,
            self.hi / b.lo,
            self.hi / b.hi,
        ]);
        Interval::outward(c.lo, c.hi, 1)
    }
    fn powi(self, n: i32) -> Self {
        if n == 0 {
            return Interval::point(1.0);
        }
        if n < 0 {
            return Interval::point(1.0).div(self.powi(-n));
        }
        // Repeated multiplication (each step rounded outward); for even powers of an
        // interval around 0 the lower end is 0.
        let base = if n % 2 == 0 { self.abs() } else { self };
        let mut acc = base;
        for _ in 1..n {
            acc = acc.mul(base);
        }
        if n % 2 == 0 && !acc.is_nan() {
            acc.lo = acc.lo.max(0.0);
        }
        acc
    }
    fn powf(self, c: f64) -> Self {
        // a^c = exp(c ln a), defined for a > 0 (and at 0 for c > 0).
        if self.is_nan() {
            return Interval::NAN;
        }
        if self.lo <= 0.0 {
            if c > 0.0 && self.lo == 0.0 {
                let hi = Interval::point(self.hi).ln().mul(Interval::point(c)).exp();
                return Interval::new(0.0, hi.hi);
            }
            return Interval::NAN;
        }
        self.ln().mul(Interval::point(c)).exp()
    }
    fn pow(self, b: Self) -> Self {
        if self.is_nan() || b.is_nan() || self.lo <= 0.0 {
            return Interval::NAN;
        }
        self.ln().mul(b).exp()
    }
    fn call1(self, f: Func1) -> Self {
        match f {
            Func1::Sin => self.sin_of(),
            Func1::Cos => Interval::outward(self.lo + FRAC_PI_2, self.hi + FRAC_PI_2, 2).sin_of(),
            Func1::Tan => {
                // Continuous between poles at pi/2 + k pi.
                let k = ((self.lo - FRAC_PI_2) / PI).ceil();
                if !(self.lo.is_finite() && self.hi.is_finite()) {
                    Interval::NAN
                } else if self.mag() >= SIN_CREST_LIMIT || FRAC_PI_2 + k * PI <= self.hi {
                    Interval::ENTIRE
                } else {
                    self.monotone(f64::tan, true)
                }
            }
            Func1::Exp => {
                let r = self.monotone(math::exp, true);
                if r.is_nan() {
                    r
                } else {
                    Interval::new(r.lo.max(0.0), r.hi)
                }
            }
            // ln 0 = -inf; below 0 the value is NaN, so the whole line.
            Func1::Ln => {
                if !self.defined_from(0.0) {
                    Interval::NAN
                } else if self.lo == 0.0 {
                    Interval::new(f64::NEG_INFINITY, self.monotone(math::ln, true).hi)
                } else {
                    self.monotone(math::ln, true)
                }
            }
            Func1::Sqrt => {
                if !self.defined_from(0.0) {
                    return Interval::NAN;
                }
                let r = self.monotone(f64::sqrt, true);
                Interval::new(r.lo.max(0.0), r.hi)
            }
            Func1::Tanh => self.monotone(math::tanh, true).clamp(-1.0, 1.0),
            Func1::Abs => self.abs(),
            // Into (-pi, pi]; the identity when the whole interval is already there.
            Func1::Wrap => {
                if !(self.lo.is_finite() && self.hi.is_finite()) {
                    // The wrap of an infinity (or a NaN) is NaN.
                    Interval::NAN
                } else if self.lo > -PI && self.hi <= PI {
                    self
                } else {
                    Interval::new(-PI, PI).widen(1e-15)
                }
            }
        }
    }
    fn call2(self, f: Func2, b: Self) -> Self {
        match f {
            Func2::Min => self.min(&b),
            Func2::Max => self.max(&b),
            Func2::Atan2 => {
                // atan2(y, x) with x > 0 is atan(y / x), monotone in y / x.
                if self.is_nan() || b.is_nan() {
                    Interval::NAN
                } else if b.lo > 0.0 {
                    self.div(b).monotone(f64::atan, true)
                } else {
                    Interval::new(-PI, PI).widen(1e-15)
                }
            }
        }
    }
}

impl Interval {
    pub fn ln(self) -> Interval {
        self.call1(Func1::Ln)
    }
    pub fn exp(self) -> Interval {
        self.call1(Func1::Exp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};

    /// A random interval and points inside it.
    fn sample(rng: &mut Xoshiro256PlusPlus, lo: f64, hi: f64) -> (Interval, [f64; 8]) {
        let a = rng.random_range(lo..hi);
        let b = rng.random_range(lo..hi);
        let iv = Interval::new(a.min(b), a.max(b));
        let mut pts = [0.0; 8];
        pts[0] = iv.lo;
        pts[1] = iv.hi;
        for p in &mut pts[2..] {
            *p = if iv.lo < iv.hi {
                rng.random_range(iv.lo..=iv.hi)
            } else {
                iv.lo
            };
        }
        (iv, pts)
    }

    // `scale` is `mul` by a point, bit for bit: random, zero, signed-zero and
    // infinite ends and factors, and NaN.
    #[test]
    fn scale_is_mul_by_a_point() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
        let specials = [
            0.0,
            -0.0,
            1.0,
            -1.0,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e-310,
            -3e300,
        ];
        let pick = |rng: &mut Xoshiro256PlusPlus| {
            if rng.random_range(0..4) == 0 {
                specials[rng.random_range(0..specials.len())]
            } else {
                rng.random_range(-1e3..1e3)
            }
        };
        for _ in 0..100_000 {
            let (a, b, w) = (pick(&mut rng), pick(&mut rng), pick(&mut rng));
            let x = Interval::new(a.min(b), a.max(b));
            let (want, got) = (x.mul(Interval::point(w)), x.scale(w));
            assert!(
                want.lo.to_bits() == got.lo.to_bits() && want.hi.to_bits() == got.hi.to_bits()
                    || want.is_nan() && got.is_nan(),
                "{x:?} * {w}: {want:?} against {got:?}"
            );
        }
        assert!(Interval::NAN.scale(2.0).is_nan() && Interval::point(1.0).scale(f64::NAN).is_nan());
    }

    // Every operation contains the f64 result at every sampled point of its operands,
    // for 20 000 random intervals each.
    #[test]
    fn every_operation_encloses_its_pointwise_results() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        type Op1 = (
            &'static str,
            fn(Interval) -> Interval,
            fn(f64) -> f64,
            f64,
            f64,
        );
        let unary: [Op1; 11] = [
            ("neg", |a| a.neg(), |x| -x, -10.0, 10.0),
            ("sin", |a| a.call1(Func1::Sin), math::sin, -20.0, 20.0),
            ("cos", |a| a.call1(Func1::Cos), math::cos, -20.0, 20.0),
            ("tan", |a| a.call1(Func1::Tan), f64::tan, -3.0, 3.0),
            ("exp", |a| a.call1(Func1::Exp), math::exp, -20.0, 20.0),
            ("ln", |a| a.call1(Func1::Ln), math::ln, 1e-6, 50.0),
            ("sqrt", |a| a.call1(Func1::Sqrt), f64::sqrt, 0.0, 50.0),
            ("tanh", |a| a.call1(Func1::Tanh), math::tanh, -5.0, 5.0),
            ("abs", |a| a.call1(Func1::Abs), f64::abs, -5.0, 5.0),
            ("x^3", |a| a.powi(3), |x| x.powi(3), -5.0, 5.0),
            ("x^2", |a| a.powi(2), |x| x.powi(2), -5.0, 5.0),
        ];
        for (name, f, g, lo, hi) in unary {
            for _ in 0..20_000 {
                let (iv, pts) = sample(&mut rng, lo, hi);
                let r = f(iv);
                for p in pts {
                    let v = g(p);
                    assert!(
                        r.contains(v),
                        "{name}({iv:?}) = {r:?} misses {name}({p}) = {v}"
                    );
                }
            }
        }
        type Op2 = (
            &'static str,
            fn(Interval, Interval) -> Interval,
            fn(f64, f64) -> f64,
        );
        let binary: [Op2; 6] = [
            ("add", |a, b| a.add(b), |x, y| x + y),
            ("sub", |a, b| a.sub(b), |x, y| x - y),
            ("mul", |a, b| a.mul(b), |x, y| x * y),
            ("div", |a, b| a.div(b), |x, y| x / y),
            ("atan2", |a, b| a.call2(Func2::Atan2, b), math::atan2),
            ("pow", |a, b| a.pow(b), f64::powf),
        ];
        for (name, f, g) in binary {
            for _ in 0..20_000 {
                let lo = if name == "pow" { 0.01 } else { -10.0 };
                let (a, pa) = sample(&mut rng, lo, 10.0);
                let (b, pb) = sample(&mut rng, -3.0, 3.0);
                let r = f(a, b);
                if r.is_nan() {
                    // Only `0 / 0` is NaN among these.
                    assert!(
                        name == "div" && a.contains(0.0) && b.contains(0.0),
                        "{name}({a:?}, {b:?})"
                    );
                    continue;
                }
                for (x, y) in pa.iter().zip(pb.iter()) {
                    let v = g(*x, *y);
                    if v.is_finite() {
                        assert!(r.contains(v), "{name}({a:?}, {b:?}) = {r:?} misses {v}");
                    }
                }
            }
        }
    }

    // A value that is NaN at some point of the operands gives `NAN`, never an
    // inverted, whole-line or finite interval that a `lo >= 0` or `hi < 0` test could
    // read as proven; and every operation on `NAN` is `NAN` again (the audit's list:
    // tanh, exp, abs, even powers, clamp, min, max, atan2, x * 0).
    #[test]
    fn an_operation_that_is_nan_somewhere_gives_nan_and_keeps_it() {
        let cases = [
            ("ln of [-1, 2]", Interval::new(-1.0, 2.0).call1(Func1::Ln)),
            ("ln of [-2, -1]", Interval::new(-2.0, -1.0).call1(Func1::Ln)),
            (
                "sqrt of [-1, 4]",
                Interval::new(-1.0, 4.0).call1(Func1::Sqrt),
            ),
            (
                "sqrt of [-4, -1]",
                Interval::new(-4.0, -1.0).call1(Func1::Sqrt),
            ),
            ("x^0.5 of [-1, 4]", Interval::new(-1.0, 4.0).powf(0.5)),
            (
                "[1, inf] / [1, inf]",
                Interval::new(1.0, f64::INFINITY).div(Interval::new(1.0, f64::INFINITY)),
            ),
            (
                "[-1, 1] / [-1, 1]",
                Interval::new(-1.0, 1.0).div(Interval::new(-1.0, 1.0)),
            ),
            (
                "inf - inf",
                Interval::point(f64::INFINITY).sub(Interval::point(f64::INFINITY)),
            ),
            ("the point NaN", Interval::point(f64::NAN)),
            (
                "NaN + 1",
                Interval::point(f64::NAN).add(Interval::point(1.0)),
            ),
            (
                "hull with NaN",
                Interval::new(0.0, 1.0).hull(&Interval::point(f64::NAN)),
            ),
            (
                "ln(sqrt([-1, 1]))",
                Interval::new(-1.0, 1.0).call1(Func1::Sqrt).ln(),
            ),
            ("sin of NaN", Interval::point(f64::NAN).call1(Func1::Sin)),
            (
                "sin of [0, inf]",
                Interval::new(0.0, f64::INFINITY).call1(Func1::Sin),
            ),
        ];
        for (name, r) in cases {
            assert!(r.is_nan(), "{name}: {r:?}");
        }
        let nan = Interval::new(-1.0, 1.0).call1(Func1::Sqrt);
        let one = Interval::new(0.0, 1.0);
        let kept = [
            ("tanh", nan.call1(Func1::Tanh)),
            ("exp", nan.call1(Func1::Exp)),
            ("abs", nan.call1(Func1::Abs)),
            ("sin", nan.call1(Func1::Sin)),
            ("cos", nan.call1(Func1::Cos)),
            ("tan", nan.call1(Func1::Tan)),
            ("wrap", nan.call1(Func1::Wrap)),
            ("x^2", nan.powi(2)),
            ("x^4", nan.powi(4)),
            ("x^-2", nan.powi(-2)),
            ("x^1.5", nan.powf(1.5)),
            ("clamp", nan.clamp(-1.0, 1.0)),
            ("min", one.min(&nan)),
            ("max", nan.max(&one)),
            ("atan2(nan, 1)", nan.call2(Func2::Atan2, one)),
            ("atan2(1, nan)", one.call2(Func2::Atan2, nan)),
            ("nan * 0", nan.mul(Interval::point(0.0))),
            ("0 * nan", Interval::point(0.0).mul(nan)),
            ("nan / 2", nan.div(Interval::point(2.0))),
            ("2 / nan", Interval::point(2.0).div(nan)),
            ("-nan", nan.neg()),
            ("nan - nan", nan.sub(nan)),
            ("widen", nan.widen(1.0)),
            ("pow", one.pow(nan)),
        ];
        for (name, r) in kept {
            assert!(r.is_nan(), "{name} of NaN: {r:?}");
            let passes = r.lo >= 0.0 || r.hi < 0.0;
            assert!(!passes, "{name}: a test passes on {r:?}");
        }
        // A quotient by an interval around 0 that is never 0 / 0 is some number or an
        // infinity: the whole line, not NaN.
        assert_eq!(
            Interval::new(1.0, 2.0).div(Interval::new(-1.0, 1.0)),
            Interval::ENTIRE
        );
        // At the edge of the domain, and inside it, the values are finite and held.
        let r = Interval::new(0.0, 4.0).call1(Func1::Sqrt);
        assert!(r.contains(0.0) && r.contains(2.0) && r.lo >= 0.0);
        let r = Interval::new(0.0, 1.0).call1(Func1::Ln);
        assert!(r.lo == f64::NEG_INFINITY && r.contains(0.0));
    }

    // The audit's crest: the adjacent floats around 36204801719.057813 hold a crest of
    // `sin`, which the crest test, rounding `k` one too high, missed (upper end
    // 0.99999999999952). Beyond `SIN_CREST_LIMIT` the bound is [-1, 1]; below it, at
    // 20 000 intervals of a few floats around computed crests and troughs at every
    // magnitude up to the limit, the bound holds `sin` of every float inside.
    #[test]
    fn sin_and_cos_keep_their_crests_at_large_arguments() {
        let a = 36204801719.05781f64;
        let r = Interval::new(a, a.next_up()).call1(Func1::Sin);
        assert!(
            r.hi >= 1.0 && r.lo <= math::sin(a).min(math::sin(a.next_up())),
            "{r:?}"
        );
        let c = Interval::new(a, a.next_up()).call1(Func1::Cos);
        assert!(c.lo <= -1.0 && c.hi >= 1.0, "{c:?}");
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
        for i in 0..20_000 {
            let magnitude = 10f64.powf(rng.random_range(0.0..6.9));
            let k = (magnitude / TAU).floor() * if i % 2 == 0 { 1.0 } else { -1.0 };
            let phase = if i % 4 < 2 { FRAC_PI_2 } else { -FRAC_PI_2 };
            let centre = phase + k * TAU;
            let (mut lo, mut hi) = (centre, centre);
            for _ in 0..rng.random_range(0..8) {
                lo = lo.next_down();
            }
            for _ in 0..rng.random_range(0..8) {
                hi = hi.next_up();
            }
            assert!(hi.abs() < SIN_CREST_LIMIT);
            let iv = Interval::new(lo, hi);
            let (s, c) = (iv.call1(Func1::Sin), iv.call1(Func1::Cos));
            let mut x = lo;
            while x <= hi {
                assert!(
                    s.contains(math::sin(x)),
                    "sin {iv:?} = {s:?} misses sin({x}) = {}",
                    math::sin(x)
                );
                assert!(
                    c.contains(math::cos(x)),
                    "cos {iv:?} = {c:?} misses cos({x}) = {}",
                    math::cos(x)
                );
                x = x.next_up();
            }
        }
    }

    #[test]
    fn rounding_is_outward() {
        // The sum of the doubles 0.1 and 0.2 is not a double; the rounded sum is
        // strictly inside the interval, one ulp from each end.
        let s = Interval::point(0.1).add(Interval::point(0.2));
        assert!(s.lo < 0.1 + 0.2 && 0.1 + 0.2 < s.hi);
        assert_eq!((s.lo.next_up(), s.hi.next_down()), (0.1 + 0.2, 0.1 + 0.2));
        // A crest inside: sin reaches 1.
        let r = Interval::new(1.0, 2.0).call1(Func1::Sin);
        assert_eq!(r.hi, 1.0);
        assert!(r.lo <= math::sin(1.0));
    }

    /// `sum_enclosure` against the exact sum (astro-float at 4096 bits holds every sum
    /// of products of doubles exactly): 20 000 dot products of up to 65 terms with
    /// `f32` weights, over intervals of mixed scales, near cancellation and subnormal.
    #[test]
    fn a_sum_enclosure_holds_the_exact_sum() {
        use astro_float::{BigFloat, RoundingMode};
        const BITS: usize = 4096;
        let rm = RoundingMode::None;
        let big = |v: f64| BigFloat::from_f64(v, BITS);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(34);
        let mut cancelled = 0;
        for case in 0..20_000 {
            let k = rng.random_range(0..=64usize);
            let scale = |rng: &mut Xoshiro256PlusPlus| match case % 4 {
                0 => 1.0,
                1 => 2f64.powi(rng.random_range(-60..60)),
                2 => 2f64.powi(rng.random_range(-1074..-1000)),
                _ => 2f64.powi(rng.random_range(-30..30)),
            };
            let b = rng.random_range(-1.0..1.0f32) as f64;
            let mut terms = Vec::new();
            for _ in 0..k {
                let w = (rng.random_range(-2.0..2.0) * scale(&mut rng)) as f32 as f64;
                let c = rng.random_range(-3.0..3.0) * scale(&mut rng);
                let r = rng.random_range(0.0..1.0) * c.abs();
                terms.push((w, Interval::new(c - r, c + r)));
            }
            // Near cancellation: the last term brings the low end close to zero.
            if case % 3 == 0 && k > 0 {
                let partial: f64 = b + terms[..k - 1]
                    .iter()
                    .map(|(w, a)| (w * a.lo).min(w * a.hi))
                    .sum::<f64>();
                let lo = -partial;
                terms[k - 1] = (1.0, Interval::new(lo, lo + lo.abs() * 1e-9));
                cancelled += 1;
            }
            let (mut mid, mut rad, mut mag) = (b, 0.0, b.abs());
            for (w, a) in &terms {
                let (m, r) = a.mid_rad();
                mid += w * m;
                rad += w.abs() * r;
                mag += w.abs() * m.abs();
            }
            let e = sum_enclosure(mid, rad, mag, k + 1).expect("finite terms");
            let (mut lo, mut hi) = (big(b), big(b));
            for (w, a) in &terms {
                let (p, q) = (
                    big(*w).mul(&big(a.lo), BITS, rm),
                    big(*w).mul(&big(a.hi), BITS, rm),
                );
                let (small, large) = if *w >= 0.0 { (p, q) } else { (q, p) };
                lo = lo.add(&small, BITS, rm);
                hi = hi.add(&large, BITS, rm);
            }
            assert!(
                big(e.lo) <= lo && hi <= big(e.hi),
                "case {case}: {terms:?} + {b}: {e:?}"
            );
        }
        assert!(cancelled > 6000);
        // What is not finite is left to the interval operations.
        for a in [
            Interval::NAN,
            Interval::ENTIRE,
            Interval::new(0.0, f64::INFINITY),
        ] {
            let (m, r) = a.mid_rad();
            assert!(
                sum_enclosure(0.5 + m, r, 0.5 + m.abs(), 2).is_none(),
                "{a:?}"
            );
        }
    }
}
