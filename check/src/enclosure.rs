//! The checker's own arithmetic: a closed range of `f64` with a flag for "may be NaN".
//!
//! Sums, products, quotients and square roots are rounded in the right direction
//! exactly: the result rounded to nearest, and the sign of its error from an
//! error-free transformation (Knuth's two-sum; the fused multiply-add residual of a
//! product, a quotient or a root) says on which side the exact value lies. Where that
//! transformation is not exact (overflow, results near the subnormal range) the result
//! moves one ulp outward, which a correctly rounded result is always within. The
//! elementary functions come from `pxfm` (correctly rounded or within half an ulp,
//! measured against MPFR) and move [`FUNCTION_ULPS`] outward: that also covers the
//! `libm` values the deployed feature map computes (within 2 ulps). Nothing here is
//! shared with `cbfd_core::interval`.

use cbfd_core::expr::{Func1, Func2};
use cbfd_core::symbolic::Scalar;
use std::f64::consts::PI;

/// Ulps an elementary function's enclosure moves outward.
pub const FUNCTION_ULPS: u32 = 4;

/// `[lo, hi]`; `nan`: some value in it may be NaN (then nothing about it is proven).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Enclosure {
    pub lo: f64,
    pub hi: f64,
    pub nan: bool,
}

const EVERYTHING: Enclosure = Enclosure {
    lo: f64::NEG_INFINITY,
    hi: f64::INFINITY,
    nan: true,
};

/// Below this magnitude a product's or quotient's residual may not be exact.
const TINY: f64 = 1e-290;

fn reliable(v: f64) -> bool {
    v.is_finite() && (v == 0.0 || v.abs() > TINY)
}

/// `a + b` rounded down (`up = false`) or up.
pub(crate) fn add_directed(a: f64, b: f64, up: bool) -> f64 {
    let s = a + b;
    // An overflow to an infinity: the exact sum lies beyond the largest finite value.
    if !s.is_finite() {
        return if up { s.next_up() } else { s.next_down() };
    }
    // Two-sum: s + e == a + b exactly.
    let bb = s - a;
    let e = (a - (s - bb)) + (b - bb);
    match (up, e > 0.0, e < 0.0) {
        (true, true, _) => s.next_up(),
        (false, _, true) => s.next_down(),
        _ => s,
    }
}

fn mul_directed(a: f64, b: f64, up: bool) -> f64 {
    let p = a * b;
    if a == 0.0 || b == 0.0 {
        return p;
    }
    if !reliable(p) {
        return if up { p.next_up() } else { p.next_down() };
    }
    let e = a.mul_add(b, -p);
    match (up, e > 0.0, e < 0.0) {
        (true, true, _) => p.next_up(),
        (false, _, true) => p.next_down(),
        _ => p,
    }
}

fn div_directed(a: f64, b: f64, up: bool) -> f64 {
    let q = a / b;
    if a == 0.0 {
        return q;
    }
    if !reliable(q) || !reliable(a) {
        return if up { q.next_up() } else { q.next_down() };
    }
    // a - q b, exact; the exact quotient lies above q when it has b's sign.
    let r = (-q).mul_add(b, a);
    let above = (r > 0.0) == (b > 0.0) && r != 0.0;
    let below = (r > 0.0) != (b > 0.0) && r != 0.0;
    match (up, above, below) {
        (true, true, _) => q.next_up(),
        (false, _, true) => q.next_down(),
        _ => q,
    }
}

fn sqrt_directed(a: f64, up: bool) -> f64 {
    let s = a.sqrt();
    if a == 0.0 || !a.is_finite() {
        return s;
    }
    if !reliable(a) {
        return if up { s.next_up() } else { s.next_down() };
    }
    let r = (-s).mul_add(s, a);
    match (up, r > 0.0, r < 0.0) {
        (true, true, _) => s.next_up(),
        (false, _, true) => s.next_down(),
        _ => s,
    }
}

fn down(v: f64, ulps: u32) -> f64 {
    (0..ulps).fold(v, |v, _| v.next_down())
}

fn up(v: f64, ulps: u32) -> f64 {
    (0..ulps).fold(v, |v, _| v.next_up())
}

impl Enclosure {
    pub fn new(lo: f64, hi: f64) -> Enclosure {
        if lo.is_nan() || hi.is_nan() {
            return EVERYTHING;
        }
        Enclosure {
            lo: lo.min(hi),
            hi: lo.max(hi),
            nan: false,
        }
    }

    pub fn point(v: f64) -> Enclosure {
        Enclosure::new(v, v)
    }

    fn with_nan(self, nan: bool) -> Enclosure {
        if nan {
            EVERYTHING
        } else {
            self
        }
    }

    pub fn contains_zero(&self) -> bool {
        self.lo <= 0.0 && 0.0 <= self.hi
    }

    /// Exactly `{0}`.
    pub fn is_zero(&self) -> bool {
        !self.nan && self.lo == 0.0 && self.hi == 0.0
    }

    /// The largest magnitude in it.
    pub fn mag(&self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    pub fn plus(self, b: Enclosure) -> Enclosure {
        let nan = self.nan
            || b.nan
            || (self.lo == f64::NEG_INFINITY && b.hi == f64::INFINITY)
            || (self.hi == f64::INFINITY && b.lo == f64::NEG_INFINITY);
        Enclosure {
            lo: add_directed(self.lo, b.lo, false),
            hi: add_directed(self.hi, b.hi, true),
            nan: false,
        }
        .with_nan(nan)
    }

    pub fn negated(self) -> Enclosure {
        Enclosure {
            lo: -self.hi,
            hi: -self.lo,
            nan: self.nan,
        }
    }

    pub fn minus(self, b: Enclosure) -> Enclosure {
        self.plus(b.negated())
    }

    /// The least and largest of `op` over the four pairs of ends, each rounded
    /// outward by `op`'s direction; any NaN (0 times an unbounded end, say) may be one.
    fn over_corners(self, b: Enclosure, op: fn(f64, f64, bool) -> f64) -> Enclosure {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for x in [self.lo, self.hi] {
            for y in [b.lo, b.hi] {
                let (l, h) = (op(x, y, false), op(x, y, true));
                if l.is_nan() || h.is_nan() {
                    return EVERYTHING;
                }
                lo = lo.min(l);
                hi = hi.max(h);
            }
        }
        Enclosure { lo, hi, nan: false }
    }

    pub fn times(self, b: Enclosure) -> Enclosure {
        if self.nan || b.nan {
            return EVERYTHING;
        }
        self.over_corners(b, mul_directed)
    }

    pub fn divided_by(self, b: Enclosure) -> Enclosure {
        if self.nan || b.nan || b.contains_zero() {
            return EVERYTHING;
        }
        self.over_corners(b, div_directed)
    }

    pub fn abs(self) -> Enclosure {
        if self.lo >= 0.0 {
            self
        } else if self.hi <= 0.0 {
            self.negated()
        } else {
            Enclosure {
                lo: 0.0,
                hi: self.mag(),
                nan: self.nan,
            }
            .with_nan(self.nan)
        }
    }

    /// `x^n` for an integer `n`, from `x`'s ends (monotone in `|x|`).
    pub fn power(self, n: i32) -> Enclosure {
        if self.nan {
            return EVERYTHING;
        }
        if n == 0 {
            return Enclosure::point(1.0);
        }
        if n < 0 {
            return Enclosure::point(1.0).divided_by(self.power(-n));
        }
        // Each end's power by repeated products, then `n` ulps out for the deployed
        // `powi`, which rounds once per product of its repeated squaring.
        let of = |v: f64| (0..n - 1).fold(Enclosure::point(v), |p, _| p.times(Enclosure::point(v)));
        let ulps = n.min(64) as u32;
        if n % 2 == 1 {
            return Enclosure::new(down(of(self.lo).lo, ulps), up(of(self.hi).hi, ulps));
        }
        let a = self.abs();
        Enclosure::new(down(of(a.lo).lo, ulps).max(0.0), up(of(a.hi).hi, ulps))
    }

    pub fn sqrt(self) -> Enclosure {
        if self.nan || self.lo < 0.0 {
            return EVERYTHING;
        }
        Enclosure {
            lo: sqrt_directed(self.lo, false),
            hi: sqrt_directed(self.hi, true),
            nan: false,
        }
    }

    /// An increasing function `f` over the range, moved out by [`FUNCTION_ULPS`] (and
    /// the smallest normal, for results near zero), within `[floor, ceil]`.
    fn increasing(self, f: fn(f64) -> f64, floor: f64, ceil: f64) -> Enclosure {
        if self.nan {
            return EVERYTHING;
        }
        let lo = down(f(self.lo), FUNCTION_ULPS) - f64::MIN_POSITIVE;
        let hi = up(f(self.hi), FUNCTION_ULPS) + f64::MIN_POSITIVE;
        Enclosure::new(lo.max(floor), hi.min(ceil))
    }

    pub fn exp(self) -> Enclosure {
        self.increasing(pxfm::f_exp, 0.0, f64::INFINITY)
    }

    pub fn ln(self) -> Enclosure {
        if self.nan || self.lo < 0.0 {
            return EVERYTHING;
        }
        self.increasing(pxfm::f_log, f64::NEG_INFINITY, f64::INFINITY)
    }

    pub fn tanh(self) -> Enclosure {
        self.increasing(pxfm::f_tanh, -1.0, 1.0)
    }

    pub fn atan(self) -> Enclosure {
        self.increasing(pxfm::f_atan, -PI_ABOVE / 2.0, PI_ABOVE / 2.0)
    }

    /// `x / pi` over the range: where the crests and poles of the circular functions
    /// lie, in half turns.
    fn half_turns(self) -> Enclosure {
        self.divided_by(Enclosure::new(PI, PI_ABOVE))
    }

    /// Whether some `t` in the range of half turns is `2k + offset` for an integer `k`.
    fn meets(t: Enclosure, offset: f64, period: f64) -> bool {
        let k = ((t.lo - offset) / period).ceil();
        (-1..=1).any(|d| {
            let at = (k + d as f64) * period + offset;
            t.lo <= at && at <= t.hi
        })
    }

    /// `sin` (`phase` 0) or `cos` (`phase` 1): monotone between crests, which the range
    /// is tested for in half turns.
    fn circular(self, phase: u8) -> Enclosure {
        // sin and cos of an infinity are NaN.
        if self.nan || !self.lo.is_finite() || !self.hi.is_finite() {
            return EVERYTHING;
        }
        let whole = Enclosure::new(-1.0, 1.0);
        // Beyond 2^40 the half turns are too coarse to place crests; a range of a
        // whole turn holds both.
        if self.mag() > 1.0e12 || self.hi - self.lo >= 7.0 {
            return whole;
        }
        let t = self.half_turns();
        // sin: maxima at t = 2k + 1/2, minima at 2k + 3/2; cos: at 2k and 2k + 1.
        let (top, bottom) = if phase == 0 { (0.5, 1.5) } else { (0.0, 1.0) };
        let f: fn(f64) -> f64 = if phase == 0 { pxfm::f_sin } else { pxfm::f_cos };
        let (a, b) = (f(self.lo), f(self.hi));
        let mut lo = down(a.min(b), FUNCTION_ULPS) - f64::MIN_POSITIVE;
        let mut hi = up(a.max(b), FUNCTION_ULPS) + f64::MIN_POSITIVE;
        if Self::meets(t, top, 2.0) {
            hi = 1.0;
        }
        if Self::meets(t, bottom, 2.0) {
            lo = -1.0;
        }
        Enclosure::new(lo.max(-1.0), hi.min(1.0))
    }

    pub fn sin(self) -> Enclosure {
        self.circular(0)
    }

    pub fn cos(self) -> Enclosure {
        self.circular(1)
    }

    /// Increasing between its poles at `t = k + 1/2` half turns; a range with a pole
    /// is the whole line (never NaN for finite input).
    pub fn tan(self) -> Enclosure {
        if self.nan || !self.lo.is_finite() || !self.hi.is_finite() {
            return EVERYTHING;
        }
        if self.hi - self.lo >= 3.2 || Self::meets(self.half_turns(), 0.5, 1.0) {
            return Enclosure::new(f64::NEG_INFINITY, f64::INFINITY);
        }
        self.increasing(pxfm::f_tan, f64::NEG_INFINITY, f64::INFINITY)
    }

    /// `atan2(y, x)` with `self` as `y`: `atan(y / x)` right of the axis, `pi/2 -
    /// atan(x / y)` above it, `-pi/2 - atan(x / y)` below; `[-pi, pi]` otherwise.
    pub fn atan2(self, x: Enclosure) -> Enclosure {
        if self.nan || x.nan {
            return EVERYTHING;
        }
        let half_pi = Enclosure::new(PI / 2.0, PI_ABOVE / 2.0);
        if x.lo > 0.0 {
            self.divided_by(x).atan()
        } else if self.lo > 0.0 {
            half_pi.minus(x.divided_by(self).atan())
        } else if self.hi < 0.0 {
            half_pi.negated().minus(x.divided_by(self).atan())
        } else {
            Enclosure::new(-PI_ABOVE, PI_ABOVE)
        }
    }

    /// `x - 2 pi k`, the shift by whole turns into `(-pi, pi]` that `cbfd`'s `wrap`
    /// computes (`k = ceil((x - pi) / (2 pi))`): the range shifted when `k` is the same
    /// over it (with room for the rounding of the quotient), else `[-pi, pi]`.
    pub fn wrap(self) -> Enclosure {
        if self.nan || !self.lo.is_finite() || !self.hi.is_finite() {
            return EVERYTHING;
        }
        let range = Enclosure::new(-PI_ABOVE - 1e-12, PI_ABOVE + 1e-12);
        if self.mag() > 1.0e12 {
            return range;
        }
        let turns = |v: f64| (v - PI) / (2.0 * PI);
        let (a, b) = (turns(self.lo), turns(self.hi));
        let k = a.ceil();
        let room = 1e-9;
        if b.ceil() == k && a > k - 1.0 + room && b < k - room {
            let tau = Enclosure::new(2.0 * PI, 2.0 * PI_ABOVE);
            let shifted = self.minus(tau.times(Enclosure::point(k)));
            // The deployed `x - k TAU` rounds `k TAU` (half an ulp of it) and the
            // difference.
            let slack = 2.0 * f64::EPSILON * (k.abs() * 2.0 * PI_ABOVE);
            return Enclosure::new(down(shifted.lo - slack, 2), up(shifted.hi + slack, 2));
        }
        range
    }

    pub fn min(self, b: Enclosure) -> Enclosure {
        Enclosure::new(self.lo.min(b.lo), self.hi.min(b.hi)).with_nan(self.nan || b.nan)
    }

    pub fn max(self, b: Enclosure) -> Enclosure {
        Enclosure::new(self.lo.max(b.lo), self.hi.max(b.hi)).with_nan(self.nan || b.nan)
    }

    /// `x^y` for `x >= 0`, as `exp(y ln x)`, moved out for the deployed `pow`.
    pub fn pow(self, y: Enclosure) -> Enclosure {
        if self.nan || y.nan || self.lo < 0.0 {
            return EVERYTHING;
        }
        let v = y.times(self.ln()).exp();
        Enclosure::new(down(v.lo, FUNCTION_ULPS), up(v.hi, FUNCTION_ULPS)).with_nan(v.nan)
    }
}

/// The `f64` just above `pi` (`std::f64::consts::PI` lies below it).
pub const PI_ABOVE: f64 = 3.141_592_653_589_793_6;

impl Scalar for Enclosure {
    fn constant(c: f64) -> Self {
        Enclosure::point(c)
    }
    fn neg(self) -> Self {
        self.negated()
    }
    fn add(self, b: Self) -> Self {
        self.plus(b)
    }
    fn sub(self, b: Self) -> Self {
        self.minus(b)
    }
    fn mul(self, b: Self) -> Self {
        self.times(b)
    }
    fn div(self, b: Self) -> Self {
        self.divided_by(b)
    }
    fn powi(self, n: i32) -> Self {
        self.power(n)
    }
    fn powf(self, c: f64) -> Self {
        if c.fract() == 0.0 && c.abs() <= 64.0 {
            return self.power(c as i32);
        }
        self.pow(Enclosure::point(c))
    }
    fn pow(self, b: Self) -> Self {
        Enclosure::pow(self, b)
    }
    fn call1(self, f: Func1) -> Self {
        match f {
            Func1::Sin => self.sin(),
            Func1::Cos => self.cos(),
            Func1::Tan => self.tan(),
            Func1::Exp => self.exp(),
            Func1::Ln => self.ln(),
            Func1::Sqrt => self.sqrt(),
            Func1::Tanh => self.tanh(),
            Func1::Abs => self.abs(),
            Func1::Wrap => self.wrap(),
        }
    }
    fn call2(self, f: Func2, b: Self) -> Self {
        match f {
            Func2::Atan2 => self.atan2(b),
            Func2::Min => Enclosure::min(self, b),
            Func2::Max => Enclosure::max(self, b),
        }
    }
}
