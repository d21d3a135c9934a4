//! Expressions of a scenario file: `(x1 - 4)^2 + (x2 - 2.5)^2 - 0.7`, `v*cos(theta)`.
//! Parsed once at load into a flat postfix [`Program`] over a fixed-size stack, and
//! evaluated with no allocation, generic over num-dual's scalar: `f64` for the real-time
//! path, dual numbers for every Lie derivative (autodiff, no symbolic algebra).
//!
//! Grammar: numbers (`2`, `0.5`, `1e-3`), names (the caller's variables, the scenario's
//! named constants, `pi`), `+ - * / ^` (`^` binds tightest and to the right, unary minus
//! below it: `-x^2 = -(x^2)`), parentheses, and the functions `sin cos tan exp ln sqrt
//! tanh atan2 abs min max wrap` (`wrap`: an angle to `(-pi, pi]`). `abs`, `min`, `max`
//! and `wrap` have no derivative everywhere; an expression that is differentiated (the
//! dynamics, the barriers) is compiled with [`Smoothness::Differentiable`], which
//! refuses them. Every error says the column (1-based) where it is.

use num_dual::DualNum;
use smallvec::SmallVec;
use std::collections::BTreeMap;
use std::fmt;

/// Deepest stack a program may need; deeper expressions are refused at compile time.
pub const MAX_STACK: usize = 32;
/// Deepest nesting (parentheses, calls, chains of `-` and `^`) the parser follows: a
/// bound on its recursion, whatever the text.
const MAX_NESTING: usize = 256;

/// A one-argument function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Func1 {
    Sin,
    Cos,
    Tan,
    Exp,
    Ln,
    Sqrt,
    Tanh,
    Abs,
    Wrap,
}

/// A two-argument function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Func2 {
    Atan2,
    Min,
    Max,
}

/// One instruction of a postfix program.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Op {
    Const(f64),
    /// The `i`-th variable of [`Program::eval`]'s slice.
    Var(usize),
    Neg,
    Add,
    Sub,
    Mul,
    Div,
    /// `a ^ n` for a constant integer `n`.
    PowI(i32),
    /// `a ^ c` for any other constant `c`.
    PowF(f64),
    /// `a ^ b`, both computed.
    Pow,
    Call1(Func1),
    Call2(Func2),
}

/// Whether the expression will be differentiated (and so may not use `abs`, `min`,
/// `max`, `wrap`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Smoothness {
    Differentiable,
    Any,
}

/// What names mean while compiling.
#[derive(Clone, Debug, Default)]
pub struct Names<'a> {
    /// The variables, in the order of [`Program::eval`]'s slice (the states).
    pub variables: &'a [String],
    /// Named constants (`params`), substituted at compile time.
    pub constants: Option<&'a BTreeMap<String, f64>>,
    /// Names that exist but may not appear (the inputs): refused with that reason.
    pub forbidden: &'a [String],
}

/// Why an expression was refused, and where.
#[derive(Clone, Debug, PartialEq)]
pub struct ExprError {
    /// 1-based column of the offending character.
    pub column: usize,
    pub message: String,
}

impl fmt::Display for ExprError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} at column {}", self.message, self.column)
    }
}

impl std::error::Error for ExprError {}

/// A compiled expression.
#[derive(Clone, Debug, PartialEq)]
pub struct Program {
    ops: Vec<Op>,
}

impl Program {
    /// Compiles `text` with `names`.
    pub fn compile(text: &str, names: &Names, smoothness: Smoothness) -> Result<Self, ExprError> {
        let tokens = tokenize(text)?;
        let mut p = Parser {
            tokens: &tokens,
            at: 0,
            names,
            smoothness,
            ops: Vec::new(),
            end_column: text.chars().count() + 1,
            nesting: 0,
        };
        p.expr()?;
        if let Some(t) = p.tokens.get(p.at) {
            return Err(ExprError {
                column: t.column,
                message: format!("unexpected {}", t.kind.describe()),
            });
        }
        let depth = stack_depth(&p.ops);
        if depth > MAX_STACK {
            return Err(ExprError {
                column: 1,
                message: format!("the expression needs a stack of {depth}, at most {MAX_STACK}"),
            });
        }
        Ok(Program { ops: p.ops })
    }

    /// The instructions, in order.
    pub fn ops(&self) -> &[Op] {
        &self.ops
    }

    /// The variables the program reads, ascending.
    pub fn variables(&self) -> Vec<usize> {
        let mut v: Vec<usize> = self
            .ops
            .iter()
            .filter_map(|o| match o {
                Op::Var(i) => Some(*i),
                _ => None,
            })
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Whether the value depends on the variables at all (`"0"` does not).
    pub fn uses_variables(&self) -> bool {
        self.ops.iter().any(|o| matches!(o, Op::Var(_)))
    }

    /// The value at `vars` (indexed as the compile-time variables). Allocation-free for
    /// `f64` and num-dual's fixed-size duals.
    pub fn eval<D: DualNum<Primitive = f64> + 'static>(&self, vars: &[D]) -> D {
        // Inline and uninitialized until pushed: no zeroing of unused slots, and never
        // on the heap (compile refuses programs deeper than MAX_STACK).
        let mut stack: SmallVec<[D; MAX_STACK]> = SmallVec::new();
        let top = |s: &mut SmallVec<[D; MAX_STACK]>| s.pop().expect("a compiled program");
        for op in &self.ops {
            let value = match *op {
                Op::Const(c) => D::from(c),
                Op::Var(i) => vars[i].clone(),
                Op::Neg => -top(&mut stack),
                Op::PowI(n) => top(&mut stack).powi(n),
                Op::PowF(c) => crate::math::powf_d(top(&mut stack), c),
                Op::Call1(f) => call1(f, &top(&mut stack)),
                Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Pow | Op::Call2(_) => {
                    let b = top(&mut stack);
                    let a = top(&mut stack);
                    match *op {
                        Op::Add => a + b,
                        Op::Sub => a - b,
                        Op::Mul => a * b,
                        Op::Div => a / b,
                        Op::Pow => crate::math::pow_d(a, b),
                        Op::Call2(f) => call2(f, &a, b),
                        _ => unreachable!("binary ops only"),
                    }
                }
            };
            stack.push(value);
        }
        debug_assert_eq!(stack.len(), 1, "a compiled program leaves one value");
        top(&mut stack)
    }

    /// The program as numbers, appended to `out` for a fingerprint: a tag per
    /// instruction, then its operand (a constant's bits, a variable's index, a
    /// function's code).
    pub fn canonical_words(&self, out: &mut Vec<u64>) {
        out.push(self.ops.len() as u64);
        for op in &self.ops {
            let (tag, operand) = match *op {
                Op::Const(c) => (1, c.to_bits()),
                Op::Var(i) => (2, i as u64),
                Op::Neg => (3, 0),
                Op::Add => (4, 0),
                Op::Sub => (5, 0),
                Op::Mul => (6, 0),
                Op::Div => (7, 0),
                Op::PowI(n) => (8, n as i64 as u64),
                Op::PowF(c) => (9, c.to_bits()),
                Op::Pow => (10, 0),
                Op::Call1(f) => (11, f as u64),
                Op::Call2(f) => (12, f as u64),
            };
            out.push(tag);
            out.push(operand);
        }
    }
}

pub(crate) fn call1<D: DualNum<Primitive = f64> + 'static>(f: Func1, a: &D) -> D {
    if let Some(v) = crate::math::call1(f, a) {
        return v;
    }
    match f {
        Func1::Sin => a.sin(),
        Func1::Cos => a.cos(),
        Func1::Tan => a.tan(),
        Func1::Exp => a.exp(),
        Func1::Ln => a.ln(),
        Func1::Sqrt => a.sqrt(),
        Func1::Tanh => a.tanh(),
        Func1::Abs => {
            if a.re() < 0.0 {
                -a.clone()
            } else {
                a.clone()
            }
        }
        Func1::Wrap => {
            // Shift by whole turns so that the real part lands in (-pi, pi].
            use std::f64::consts::{PI, TAU};
            let re = a.re();
            let turns = ((re - PI) / TAU).ceil();
            if turns == 0.0 || !turns.is_finite() {
                a.clone()
            } else {
                a.clone() - turns * TAU
            }
        }
    }
}

pub(crate) fn call2<D: DualNum<Primitive = f64> + 'static>(f: Func2, a: &D, b: D) -> D {
    if let Some(v) = crate::math::call2(f, a, &b) {
        return v;
    }
    match f {
        Func2::Atan2 => a.atan2(b),
        Func2::Min => {
            if b.re() < a.re() {
                b
            } else {
                a.clone()
            }
        }
        Func2::Max => {
            if b.re() > a.re() {
                b
            } else {
                a.clone()
            }
        }
    }
}

fn stack_depth(ops: &[Op]) -> usize {
    let (mut top, mut most) = (0usize, 0usize);
    for op in ops {
        match op {
            Op::Const(_) | Op::Var(_) => top += 1,
            Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Pow | Op::Call2(_) => top -= 1,
            _ => {}
        }
        most = most.max(top);
    }
    most
}

#[derive(Clone, Debug, PartialEq)]
enum TokenKind {
    Number(f64),
    Name(String),
    Plus,
    Minus,
    Star,
    Slash,
    Caret,
    Open,
    Close,
    Comma,
}

impl TokenKind {
    fn describe(&self) -> String {
        match self {
            TokenKind::Number(v) => format!("number {v}"),
            TokenKind::Name(n) => format!("name \"{n}\""),
            TokenKind::Plus => "`+`".into(),
            TokenKind::Minus => "`-`".into(),
            TokenKind::Star => "`*`".into(),
            TokenKind::Slash => "`/`".into(),
            TokenKind::Caret => "`^`".into(),
            TokenKind::Open => "`(`".into(),
            TokenKind::Close => "`)`".into(),
            TokenKind::Comma => "`,`".into(),
        }
    }
}

#[derive(Clone, Debug)]
struct Token {
    kind: TokenKind,
    column: usize,
}

fn tokenize(text: &str) -> Result<Vec<Token>, ExprError> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let column = i + 1;
        let single = match c {
            ' ' | '\t' => {
                i += 1;
                continue;
            }
            '+' => Some(TokenKind::Plus),
            '-' => Some(TokenKind::Minus),
            '*' => Some(TokenKind::Star),
            '/' => Some(TokenKind::Slash),
            '^' => Some(TokenKind::Caret),
            '(' => Some(TokenKind::Open),
            ')' => Some(TokenKind::Close),
            ',' => Some(TokenKind::Comma),
            _ => None,
        };
        if let Some(kind) = single {
            out.push(Token { kind, column });
            i += 1;
            continue;
        }
        if c.is_ascii_digit() || c == '.' {
            let start = i;
            while i < chars.len() && (chars[i].is_ascii_digit() || chars[i] == '.') {
                i += 1;
            }
            // An exponent: `e` or `E`, an optional sign, digits.
            if i < chars.len() && (chars[i] == 'e' || chars[i] == 'E') {
                let mut j = i + 1;
                if j < chars.len() && (chars[j] == '+' || chars[j] == '-') {
                    j += 1;
                }
                if j < chars.len() && chars[j].is_ascii_digit() {
                    while j < chars.len() && chars[j].is_ascii_digit() {
                        j += 1;
                    }
                    i = j;
                }
            }
            let literal: String = chars[start..i].iter().collect();
            let value = literal.parse::<f64>().map_err(|_| ExprError {
                column,
                message: format!("`{literal}` is not a number"),
            })?;
            out.push(Token {
                kind: TokenKind::Number(value),
                column,
            });
            continue;
        }
        if c.is_ascii_alphabetic() || c == '_' {
            let start = i;
            while i < chars.len() && (chars[i].is_ascii_alphanumeric() || chars[i] == '_') {
                i += 1;
            }
            out.push(Token {
                kind: TokenKind::Name(chars[start..i].iter().collect()),
                column,
            });
            continue;
        }
        return Err(ExprError {
            column,
            message: format!("unexpected character `{c}`"),
        });
    }
    Ok(out)
}

struct Parser<'a> {
    tokens: &'a [Token],
    at: usize,
    names: &'a Names<'a>,
    smoothness: Smoothness,
    ops: Vec<Op>,
    end_column: usize,
    nesting: usize,
}

impl Parser<'_> {
    /// Runs `f` one level deeper; refuses text nested beyond [`MAX_NESTING`].
    fn nested(
        &mut self,
        f: impl FnOnce(&mut Self) -> Result<(), ExprError>,
    ) -> Result<(), ExprError> {
        if self.nesting >= MAX_NESTING {
            return self.error(format!("nested deeper than {MAX_NESTING} levels"));
        }
        self.nesting += 1;
        let r = f(self);
        self.nesting -= 1;
        r
    }

    fn peek(&self) -> Option<&TokenKind> {
        self.tokens.get(self.at).map(|t| &t.kind)
    }

    fn column(&self) -> usize {
        self.tokens
            .get(self.at)
            .map_or(self.end_column, |t| t.column)
    }

    fn error<T>(&self, message: impl Into<String>) -> Result<T, ExprError> {
        Err(ExprError {
            column: self.column(),
            message: message.into(),
        })
    }

    fn expect(&mut self, kind: TokenKind) -> Result<(), ExprError> {
        match self.peek() {
            Some(k) if *k == kind => {
                self.at += 1;
                Ok(())
            }
            Some(k) => {
                let found = k.describe();
                self.error(format!("expected {}, found {found}", kind.describe()))
            }
            None => self.error(format!("expected {} before the end", kind.describe())),
        }
    }

    /// `term (('+' | '-') term)*`
    fn expr(&mut self) -> Result<(), ExprError> {
        self.nested(Self::sum)
    }

    fn sum(&mut self) -> Result<(), ExprError> {
        self.term()?;
        loop {
            let op = match self.peek() {
                Some(TokenKind::Plus) => Op::Add,
                Some(TokenKind::Minus) => Op::Sub,
                _ => return Ok(()),
            };
            self.at += 1;
            self.term()?;
            self.ops.push(op);
        }
    }

    /// `unary (('*' | '/') unary)*`
    fn term(&mut self) -> Result<(), ExprError> {
        self.unary()?;
        loop {
            let op = match self.peek() {
                Some(TokenKind::Star) => Op::Mul,
                Some(TokenKind::Slash) => Op::Div,
                _ => return Ok(()),
            };
            self.at += 1;
            self.unary()?;
            self.ops.push(op);
        }
    }

    /// `'-' unary | power`
    fn unary(&mut self) -> Result<(), ExprError> {
        self.nested(|p| {
            if p.peek() == Some(&TokenKind::Minus) {
                p.at += 1;
                p.unary()?;
                p.ops.push(Op::Neg);
                return Ok(());
            }
            p.power()
        })
    }

    /// `atom ('^' unary)?`: right-associative, and a constant exponent is folded.
    fn power(&mut self) -> Result<(), ExprError> {
        self.atom()?;
        if self.peek() != Some(&TokenKind::Caret) {
            return Ok(());
        }
        self.at += 1;
        let start = self.ops.len();
        self.unary()?;
        let exponent = match self.ops[start..] {
            [Op::Const(c)] => Some(c),
            [Op::Const(c), Op::Neg] => Some(-c),
            _ => None,
        };
        match exponent {
            Some(c) => {
                self.ops.truncate(start);
                if c.fract() == 0.0 && c.abs() <= i32::MAX as f64 {
                    self.ops.push(Op::PowI(c as i32));
                } else {
                    self.ops.push(Op::PowF(c));
                }
            }
            None => self.ops.push(Op::Pow),
        }
        Ok(())
    }

    /// A number, a name, a call, or a parenthesized expression.
    fn atom(&mut self) -> Result<(), ExprError> {
        let column = self.column();
        match self.peek().cloned() {
            Some(TokenKind::Number(v)) => {
                self.at += 1;
                self.ops.push(Op::Const(v));
                Ok(())
            }
            Some(TokenKind::Open) => {
                self.at += 1;
                self.expr()?;
                self.expect(TokenKind::Close)
            }
            Some(TokenKind::Name(name)) => {
                self.at += 1;
                if self.peek() == Some(&TokenKind::Open) {
                    return self.call(&name, column);
                }
                self.name(&name, column)
            }
            Some(k) => self.error(format!("expected a value, found {}", k.describe())),
            None => self.error("expected a value before the end"),
        }
    }

    fn name(&mut self, name: &str, column: usize) -> Result<(), ExprError> {
        let names = self.names;
        if let Some(i) = names.variables.iter().position(|v| v == name) {
            self.ops.push(Op::Var(i));
        } else if let Some(v) = names.constants.and_then(|c| c.get(name)) {
            self.ops.push(Op::Const(*v));
        } else if name == "pi" {
            self.ops.push(Op::Const(std::f64::consts::PI));
        } else if names.forbidden.iter().any(|v| v == name) {
            return Err(ExprError {
                column,
                message: format!("\"{name}\" is an input; inputs appear in no expression"),
            });
        } else {
            return Err(ExprError {
                column,
                message: format!("unknown name \"{name}\""),
            });
        }
        Ok(())
    }

    fn call(&mut self, name: &str, column: usize) -> Result<(), ExprError> {
        let (op, arity, smooth) = match name {
            "sin" => (Op::Call1(Func1::Sin), 1, true),
            "cos" => (Op::Call1(Func1::Cos), 1, true),
            "tan" => (Op::Call1(Func1::Tan), 1, true),
            "exp" => (Op::Call1(Func1::Exp), 1, true),
            "ln" => (Op::Call1(Func1::Ln), 1, true),
            "sqrt" => (Op::Call1(Func1::Sqrt), 1, true),
            "tanh" => (Op::Call1(Func1::Tanh), 1, true),
            "atan2" => (Op::Call2(Func2::Atan2), 2, true),
            "abs" => (Op::Call1(Func1::Abs), 1, false),
            "wrap" => (Op::Call1(Func1::Wrap), 1, false),
            "min" => (Op::Call2(Func2::Min), 2, false),
            "max" => (Op::Call2(Func2::Max), 2, false),
            _ => {
                return Err(ExprError {
                    column,
                    message: format!("unknown function \"{name}\""),
                })
            }
        };
        if !smooth && self.smoothness == Smoothness::Differentiable {
            return Err(ExprError {
                column,
                message: format!(
                    "`{name}` has no derivative everywhere: it may appear in reference.u and \
                     nn.features, not in an expression that is differentiated"
                ),
            });
        }
        self.expect(TokenKind::Open)?;
        let mut args = 0;
        if self.peek() != Some(&TokenKind::Close) {
            loop {
                self.expr()?;
                args += 1;
                if self.peek() == Some(&TokenKind::Comma) {
                    self.at += 1;
                } else {
                    break;
                }
            }
        }
        if args != arity {
            return Err(ExprError {
                column,
                message: format!("`{name}` takes {arity} argument(s), got {args}"),
            });
        }
        self.expect(TokenKind::Close)?;
        self.ops.push(op);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_dual::{first_derivative, second_derivative};
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};

    fn vars() -> Vec<String> {
        ["x1", "x2", "theta", "v"].map(String::from).to_vec()
    }

    fn compile(text: &str, smoothness: Smoothness) -> Result<Program, ExprError> {
        let params = BTreeMap::from([("k".to_string(), 1.5), ("vd".to_string(), 2.0)]);
        let inputs = vec!["omega".to_string(), "a".to_string()];
        let v = vars();
        let names = Names {
            variables: &v,
            constants: Some(&params),
            forbidden: &inputs,
        };
        Program::compile(text, &names, smoothness)
    }

    fn value(text: &str, x: &[f64]) -> f64 {
        compile(text, Smoothness::Any).unwrap().eval(x)
    }

    #[test]
    fn expressions_evaluate_as_written_in_rust() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let wrap = |a: f64| {
            let mut w = a;
            while w > std::f64::consts::PI {
                w -= std::f64::consts::TAU;
            }
            while w <= -std::f64::consts::PI {
                w += std::f64::consts::TAU;
            }
            w
        };
        type Case = (&'static str, fn(&[f64], &dyn Fn(f64) -> f64) -> f64);
        let cases: [Case; 8] = [
            ("(x1 - 4)^2 + (x2 - 2.5)^2 - 0.7", |x, _| {
                (x[0] - 4.0).powi(2) + (x[1] - 2.5).powi(2) - 0.7
            }),
            ("v*cos(theta)", |x, _| x[3] * x[2].cos()),
            ("-x1^2 + 2^3^2 - x2/x1/2", |x, _| {
                -(x[0] * x[0]) + 512.0 - x[1] / x[0] / 2.0
            }),
            ("k*wrap(atan2(1 - x2, 1 - x1) - theta)", |x, w| {
                1.5 * w((1.0 - x[1]).atan2(1.0 - x[0]) - x[2])
            }),
            ("vd - v", |x, _| 2.0 - x[3]),
            (
                "exp(-x1) + ln(abs(x2) + 1) + sqrt(v*v + 1) + tanh(theta) + tan(0.1)",
                |x, _| {
                    (-x[0]).exp()
                        + (x[1].abs() + 1.0).ln()
                        + (x[3] * x[3] + 1.0).sqrt()
                        + x[2].tanh()
                        + 0.1f64.tan()
                },
            ),
            ("min(x1, x2) * max(theta, v) - 3e-2 + .5 + pi", |x, _| {
                x[0].min(x[1]) * x[2].max(x[3]) - 0.03 + 0.5 + std::f64::consts::PI
            }),
            ("x1^0.5 * 2^-1 + (x2^2)^v", |x, _| {
                x[0].abs().powf(0.5) * 0.5 + (x[1] * x[1]).powf(x[3])
            }),
        ];
        for _ in 0..500 {
            let x = [
                rng.random_range(0.1..9.0),
                rng.random_range(-3.0..8.0),
                rng.random_range(-9.0..9.0),
                rng.random_range(0.2..2.0),
            ];
            for (text, rust) in &cases {
                let (a, b) = (value(text, &x), rust(&x, &wrap));
                assert!(
                    (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                    "{text} at {x:?}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn wrap_lands_in_minus_pi_excluded_to_pi() {
        use std::f64::consts::PI;
        for a in [-7.0, -PI, -3.0, 0.0, 3.0, PI, 3.2, 10.0, 100.0] {
            let w = value("wrap(x1)", &[a, 0.0, 0.0, 0.0]);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            let turns = (a - w) / std::f64::consts::TAU;
            assert!((turns - turns.round()).abs() < 1e-12, "{a} -> {w}");
        }
    }

    #[test]
    fn derivatives_come_from_the_same_program() {
        // h = (x1 - 4)^2 + sin(x1) x1^3: dh/dx1 and d2h/dx1^2 by num-dual against
        // the hand-written derivatives.
        let p = compile("(x1 - 4)^2 + sin(x1)*x1^3", Smoothness::Differentiable).unwrap();
        for x1 in [-2.0, 0.3, 1.0, 4.0, 7.5] {
            let (h, dh) = first_derivative(|x| p.eval(&[x, x, x, x]), x1);
            let (_, _, d2h) = second_derivative(|x| p.eval(&[x, x, x, x]), x1);
            let (s, c) = f64::sin_cos(x1);
            let expected = (x1 - 4.0).powi(2) + s * x1.powi(3);
            let d1 = 2.0 * (x1 - 4.0) + c * x1.powi(3) + 3.0 * s * x1 * x1;
            let d2 = 2.0 - s * x1.powi(3) + 6.0 * c * x1 * x1 + 6.0 * s * x1;
            assert!((h - expected).abs() < 1e-12);
            assert!((dh - d1).abs() < 1e-10 * (1.0 + d1.abs()), "{dh} vs {d1}");
            assert!((d2h - d2).abs() < 1e-10 * (1.0 + d2.abs()), "{d2h} vs {d2}");
        }
    }

    #[test]
    fn errors_say_what_and_at_which_column() {
        for (text, smoothness, message, column) in [
            (
                "(x1 - 4)^2 + (x2 - 2.5)^2 - x3",
                Smoothness::Any,
                "unknown name \"x3\"",
                29,
            ),
            ("x1 + omega", Smoothness::Any, "\"omega\" is an input", 6),
            (
                "abs(x1)",
                Smoothness::Differentiable,
                "`abs` has no derivative",
                1,
            ),
            (
                "1 + wrap(theta)",
                Smoothness::Differentiable,
                "`wrap` has no",
                5,
            ),
            (
                "atan2(x1)",
                Smoothness::Any,
                "takes 2 argument(s), got 1",
                1,
            ),
            ("sinh(x1)", Smoothness::Any, "unknown function \"sinh\"", 1),
            ("(x1 + 2", Smoothness::Any, "expected `)` before the end", 8),
            (
                "x1 + * 2",
                Smoothness::Any,
                "expected a value, found `*`",
                6,
            ),
            ("x1 x2", Smoothness::Any, "unexpected name \"x2\"", 4),
            ("x1 # 2", Smoothness::Any, "unexpected character `#`", 4),
            ("", Smoothness::Any, "expected a value before the end", 1),
            ("1.2.3", Smoothness::Any, "`1.2.3` is not a number", 1),
        ] {
            let e = compile(text, smoothness).unwrap_err();
            assert!(
                e.message.contains(message) && e.column == column,
                "{text}: {e} (expected `{message}` at column {column})"
            );
            assert!(e.to_string().ends_with(&format!("at column {column}")));
        }
    }

    #[test]
    fn constants_fold_and_the_stack_is_bounded() {
        let p = compile("x1^2 + x2^-1 + 2^x1", Smoothness::Any).unwrap();
        assert!(p.ops().contains(&Op::PowI(2)) && p.ops().contains(&Op::PowI(-1)));
        assert!(p.ops().contains(&Op::Pow));
        assert!(!compile("0", Smoothness::Any).unwrap().uses_variables());
        assert_eq!(
            compile("k", Smoothness::Any).unwrap().ops(),
            &[Op::Const(1.5)]
        );
        // Right-nested sums need one slot per level: deeper than the stack is refused.
        let deep = (0..40).fold("x1".to_string(), |acc, _| format!("x1 + ({acc})"));
        let e = compile(&deep, Smoothness::Any).unwrap_err();
        assert!(e.message.contains("stack"), "{e}");
        // Nesting is bounded before the parser's recursion is: no overflow, an error.
        for deep in [
            "(".repeat(100_000),
            "-".repeat(100_000) + "x1",
            "2^".repeat(50_000) + "2",
        ] {
            let e = compile(&deep, Smoothness::Any).unwrap_err();
            assert!(e.message.contains("nested deeper"), "{e}");
        }
        let ok = (0..20).fold("x1".to_string(), |acc, _| format!("x1 + ({acc})"));
        assert_eq!(value(&ok, &[1.0, 0.0, 0.0, 0.0]), 21.0);
    }
}
