//! Symbolic differentiation of scenario expressions, done once at load.
//!
//! A compiled [`Program`] is replayed into a hash-consed expression [`Graph`] (equal
//! subexpressions are one node; `x + 0`, `0 * x`, `1 * x` and constant operands fold as
//! nodes are made), differentiated there by the chain rule, and the values wanted (say
//! `h`, `grad h`, `hess h`) are compiled together into one straight-line [`Tape`]:
//! one instruction per distinct node, shared work computed once. Evaluating the tape is
//! a single pass over a fixed-size register file, with no allocation, where the
//! dual-number path ran the program once per derivative direction.
//!
//! The tape is evaluated over any [`Scalar`]: `f64` on the real-time path; an
//! enclosure type evaluates the same derivatives over a box of states.

use crate::expr::{Func1, Func2, Op, Program};
use std::collections::HashMap;
use std::fmt;

/// Most instructions a tape may have; a bigger one is refused at load so that
/// evaluation never leaves its fixed-size register file.
pub const MAX_TAPE: usize = 2048;

/// Index of a node of a [`Graph`].
pub type NodeId = u32;

/// One node: an operation over earlier nodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Node {
    Const(f64),
    Var(u16),
    Neg(NodeId),
    Add(NodeId, NodeId),
    Sub(NodeId, NodeId),
    Mul(NodeId, NodeId),
    Div(NodeId, NodeId),
    PowI(NodeId, i32),
    PowF(NodeId, f64),
    Pow(NodeId, NodeId),
    Call1(Func1, NodeId),
    Call2(Func2, NodeId, NodeId),
}

/// The node with its constants as bits, so that it can key the hash-consing map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Key(u8, u64, u32, u32);

impl Node {
    fn key(&self) -> Key {
        match *self {
            Node::Const(c) => Key(0, c.to_bits(), 0, 0),
            Node::Var(i) => Key(1, i as u64, 0, 0),
            Node::Neg(a) => Key(2, 0, a, 0),
            Node::Add(a, b) => Key(3, 0, a, b),
            Node::Sub(a, b) => Key(4, 0, a, b),
            Node::Mul(a, b) => Key(5, 0, a, b),
            Node::Div(a, b) => Key(6, 0, a, b),
            Node::PowI(a, n) => Key(7, n as i64 as u64, a, 0),
            Node::PowF(a, c) => Key(8, c.to_bits(), a, 0),
            Node::Pow(a, b) => Key(9, 0, a, b),
            Node::Call1(f, a) => Key(10, f as u64, a, 0),
            Node::Call2(f, a, b) => Key(11, f as u64, a, b),
        }
    }
}

/// Why a derivative could not be taken.
#[derive(Clone, Debug, PartialEq)]
pub enum SymbolicError {
    /// `abs`, `min`, `max` or `wrap`: no derivative everywhere.
    NotDifferentiable(&'static str),
    /// The compiled values need more than [`MAX_TAPE`] instructions.
    TooLarge(usize),
    /// More than [`MAX_TAPE`] outputs: the compiled code writes each into a buffer of
    /// at most that many (several outputs may name one register, so registers alone
    /// do not bound them).
    TooManyOutputs(usize),
}

impl fmt::Display for SymbolicError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SymbolicError::NotDifferentiable(name) => {
                write!(f, "`{name}` has no derivative everywhere")
            }
            SymbolicError::TooLarge(n) => write!(
                f,
                "its derivatives need {n} instructions, at most {MAX_TAPE}"
            ),
            SymbolicError::TooManyOutputs(n) => {
                write!(f, "a tape of {n} outputs, at most {MAX_TAPE}")
            }
        }
    }
}

impl std::error::Error for SymbolicError {}

/// A hash-consed expression DAG; nodes only refer to earlier nodes.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    nodes: Vec<Node>,
    index: HashMap<Key, NodeId>,
    derivatives: HashMap<(NodeId, u16), NodeId>,
}

impl Graph {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn node(&self, id: NodeId) -> Node {
        self.nodes[id as usize]
    }

    /// Whether some node that `id` is computed from (itself included) satisfies `pred`.
    pub fn reaches(&self, id: NodeId, pred: impl Fn(&Node) -> bool) -> bool {
        let mut seen = vec![false; self.nodes.len()];
        let mut stack = vec![id];
        while let Some(at) = stack.pop() {
            if std::mem::replace(&mut seen[at as usize], true) {
                continue;
            }
            let node = self.node(at);
            if pred(&node) {
                return true;
            }
            stack.extend(children(&node));
        }
        false
    }

    fn constant_of(&self, id: NodeId) -> Option<f64> {
        match self.node(id) {
            Node::Const(c) => Some(c),
            _ => None,
        }
    }

    fn intern(&mut self, node: Node) -> NodeId {
        let key = node.key();
        if let Some(id) = self.index.get(&key) {
            return *id;
        }
        let id = self.nodes.len() as NodeId;
        self.nodes.push(node);
        self.index.insert(key, id);
        id
    }

    pub fn constant(&mut self, c: f64) -> NodeId {
        // One zero: `-0.0` and `0.0` are the same constant to every consumer here.
        self.intern(Node::Const(if c == 0.0 { 0.0 } else { c }))
    }

    pub fn var(&mut self, i: usize) -> NodeId {
        self.intern(Node::Var(i as u16))
    }

    pub fn neg(&mut self, a: NodeId) -> NodeId {
        match self.node(a) {
            Node::Const(c) => self.constant(-c),
            Node::Neg(inner) => inner,
            _ => self.intern(Node::Neg(a)),
        }
    }

    pub fn add(&mut self, a: NodeId, b: NodeId) -> NodeId {
        match (self.constant_of(a), self.constant_of(b)) {
            (Some(x), Some(y)) => self.constant(x + y),
            (Some(0.0), _) => b,
            (_, Some(0.0)) => a,
            _ => {
                if let Node::Neg(nb) = self.node(b) {
                    return self.sub(a, nb);
                }
                // Commutative: one order, so `a + b` and `b + a` are one node.
                self.intern(Node::Add(a.min(b), a.max(b)))
            }
        }
    }

    pub fn sub(&mut self, a: NodeId, b: NodeId) -> NodeId {
        match (self.constant_of(a), self.constant_of(b)) {
            (Some(x), Some(y)) => self.constant(x - y),
            (Some(0.0), _) => self.neg(b),
            (_, Some(0.0)) => a,
            _ if a == b => self.constant(0.0),
            _ => self.intern(Node::Sub(a, b)),
        }
    }

    pub fn mul(&mut self, a: NodeId, b: NodeId) -> NodeId {
        // `0 * a = 0` also for an `a` that would be infinite: the derivative of a term
        // that does not depend on a variable is zero, which is what the chain rule means.
        match (self.constant_of(a), self.constant_of(b)) {
            (Some(x), Some(y)) => self.constant(x * y),
            (Some(0.0), _) | (_, Some(0.0)) => self.constant(0.0),
            (Some(1.0), _) => b,
            (_, Some(1.0)) => a,
            (Some(-1.0), _) => self.neg(b),
            (_, Some(-1.0)) => self.neg(a),
            _ => {
                if a == b {
                    return self.powi(a, 2);
                }
                self.intern(Node::Mul(a.min(b), a.max(b)))
            }
        }
    }

    pub fn div(&mut self, a: NodeId, b: NodeId) -> NodeId {
        match (self.constant_of(a), self.constant_of(b)) {
            (Some(x), Some(y)) => self.constant(x / y),
            (Some(0.0), _) => self.constant(0.0),
            (_, Some(1.0)) => a,
            _ => self.intern(Node::Div(a, b)),
        }
    }

    pub fn powi(&mut self, a: NodeId, n: i32) -> NodeId {
        match (self.constant_of(a), n) {
            (Some(x), _) => self.constant(x.powi(n)),
            (_, 0) => self.constant(1.0),
            (_, 1) => a,
            _ => self.intern(Node::PowI(a, n)),
        }
    }

    pub fn powf(&mut self, a: NodeId, c: f64) -> NodeId {
        match self.constant_of(a) {
            Some(x) => self.constant(crate::math::powf(x, c)),
            None if c == 1.0 => a,
            None => self.intern(Node::PowF(a, c)),
        }
    }

    pub fn pow(&mut self, a: NodeId, b: NodeId) -> NodeId {
        match self.constant_of(b) {
            Some(c) if c.fract() == 0.0 && c.abs() <= i32::MAX as f64 => self.powi(a, c as i32),
            Some(c) => self.powf(a, c),
            None => self.intern(Node::Pow(a, b)),
        }
    }

    pub fn call1(&mut self, f: Func1, a: NodeId) -> NodeId {
        match self.constant_of(a) {
            Some(x) => self.constant(f64_call1(f, x)),
            None => self.intern(Node::Call1(f, a)),
        }
    }

    pub fn call2(&mut self, f: Func2, a: NodeId, b: NodeId) -> NodeId {
        match (self.constant_of(a), self.constant_of(b)) {
            (Some(x), Some(y)) => self.constant(f64_call2(f, x, y)),
            _ => self.intern(Node::Call2(f, a, b)),
        }
    }

    /// The program as a node of this graph, its variables mapped to this graph's
    /// variables in order.
    pub fn add_program(&mut self, program: &Program) -> NodeId {
        let mut stack: Vec<NodeId> = Vec::new();
        for op in program.ops() {
            let id = match *op {
                Op::Const(c) => self.constant(c),
                Op::Var(i) => self.var(i),
                Op::Neg => {
                    let a = stack.pop().expect("a compiled program");
                    self.neg(a)
                }
                Op::PowI(n) => {
                    let a = stack.pop().expect("a compiled program");
                    self.powi(a, n)
                }
                Op::PowF(c) => {
                    let a = stack.pop().expect("a compiled program");
                    self.powf(a, c)
                }
                Op::Call1(f) => {
                    let a = stack.pop().expect("a compiled program");
                    self.call1(f, a)
                }
                Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Pow | Op::Call2(_) => {
                    let b = stack.pop().expect("a compiled program");
                    let a = stack.pop().expect("a compiled program");
                    match *op {
                        Op::Add => self.add(a, b),
                        Op::Sub => self.sub(a, b),
                        Op::Mul => self.mul(a, b),
                        Op::Div => self.div(a, b),
                        Op::Pow => self.pow(a, b),
                        Op::Call2(f) => self.call2(f, a, b),
                        _ => unreachable!("binary ops only"),
                    }
                }
            };
            stack.push(id);
        }
        stack.pop().expect("a compiled program leaves one value")
    }

    /// `d node / d x_var`, by the chain rule (memoized per node and variable).
    pub fn derivative(&mut self, id: NodeId, var: usize) -> Result<NodeId, SymbolicError> {
        let key = (id, var as u16);
        if let Some(d) = self.derivatives.get(&key) {
            return Ok(*d);
        }
        let d = match self.node(id) {
            Node::Const(_) => self.constant(0.0),
            Node::Var(i) => self.constant(if i as usize == var { 1.0 } else { 0.0 }),
            Node::Neg(a) => {
                let da = self.derivative(a, var)?;
                self.neg(da)
            }
            Node::Add(a, b) => {
                let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                self.add(da, db)
            }
            Node::Sub(a, b) => {
                let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                self.sub(da, db)
            }
            Node::Mul(a, b) => {
                let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                let (l, r) = (self.mul(da, b), self.mul(a, db));
                self.add(l, r)
            }
            Node::Div(a, b) => {
                // (a/b)' = (a' - (a/b) b') / b: reuses the quotient.
                let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                let t = self.mul(id, db);
                let num = self.sub(da, t);
                self.div(num, b)
            }
            Node::PowI(a, n) => {
                let da = self.derivative(a, var)?;
                let p = self.powi(a, n - 1);
                let c = self.constant(n as f64);
                let cp = self.mul(c, p);
                self.mul(cp, da)
            }
            Node::PowF(a, c) => {
                let da = self.derivative(a, var)?;
                let p = self.powf(a, c - 1.0);
                let k = self.constant(c);
                let kp = self.mul(k, p);
                self.mul(kp, da)
            }
            Node::Pow(a, b) => {
                // (a^b)' = a^b (b' ln a + b a' / a)
                let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                let ln_a = self.call1(Func1::Ln, a);
                let t1 = self.mul(db, ln_a);
                let ba = self.mul(b, da);
                let t2 = self.div(ba, a);
                let s = self.add(t1, t2);
                self.mul(id, s)
            }
            Node::Call1(f, a) => {
                let da = self.derivative(a, var)?;
                let outer = match f {
                    Func1::Sin => self.call1(Func1::Cos, a),
                    Func1::Cos => {
                        let s = self.call1(Func1::Sin, a);
                        self.neg(s)
                    }
                    Func1::Tan => {
                        let sq = self.powi(id, 2);
                        let one = self.constant(1.0);
                        self.add(one, sq)
                    }
                    Func1::Exp => id,
                    Func1::Ln => {
                        let one = self.constant(1.0);
                        self.div(one, a)
                    }
                    Func1::Sqrt => {
                        let two = self.constant(2.0);
                        let t = self.mul(two, id);
                        let half = self.constant(1.0);
                        self.div(half, t)
                    }
                    Func1::Tanh => {
                        let sq = self.powi(id, 2);
                        let one = self.constant(1.0);
                        self.sub(one, sq)
                    }
                    Func1::Abs => return Err(SymbolicError::NotDifferentiable("abs")),
                    Func1::Wrap => return Err(SymbolicError::NotDifferentiable("wrap")),
                };
                self.mul(outer, da)
            }
            Node::Call2(f, a, b) => match f {
                Func2::Atan2 => {
                    // atan2(a, b)' = (b a' - a b') / (a^2 + b^2)
                    let (da, db) = (self.derivative(a, var)?, self.derivative(b, var)?);
                    let (t1, t2) = (self.mul(b, da), self.mul(a, db));
                    let num = self.sub(t1, t2);
                    let (a2, b2) = (self.powi(a, 2), self.powi(b, 2));
                    let den = self.add(a2, b2);
                    self.div(num, den)
                }
                Func2::Min => return Err(SymbolicError::NotDifferentiable("min")),
                Func2::Max => return Err(SymbolicError::NotDifferentiable("max")),
            },
        };
        self.derivatives.insert(key, d);
        Ok(d)
    }

    /// The tape that computes `outputs`, in that order.
    pub fn tape(&self, outputs: &[NodeId]) -> Result<Tape, SymbolicError> {
        if outputs.len() > MAX_TAPE {
            return Err(SymbolicError::TooManyOutputs(outputs.len()));
        }
        // Nodes only refer to earlier ones, so marking back from the outputs and then
        // emitting in id order is a topological order. `uses` counts the needed
        // parents of each node (and the outputs): a product read once, by a sum, is
        // fused into that sum's instruction.
        let mut needed = vec![false; self.nodes.len()];
        let mut uses = vec![0u32; self.nodes.len()];
        for o in outputs {
            needed[*o as usize] = true;
            uses[*o as usize] += 1;
        }
        for id in (0..self.nodes.len()).rev() {
            if !needed[id] {
                continue;
            }
            for child in children(&self.nodes[id]) {
                needed[child as usize] = true;
                uses[child as usize] += 1;
            }
        }
        // Registers: the variables, then the constants, then one per instruction.
        let vars = self
            .nodes
            .iter()
            .enumerate()
            .filter_map(|(id, n)| match n {
                Node::Var(i) if needed[id] => Some(*i as usize + 1),
                _ => None,
            })
            .max()
            .unwrap_or(0);
        let mut slot = vec![u32::MAX; self.nodes.len()];
        let mut constants = Vec::new();
        for (id, node) in self.nodes.iter().enumerate() {
            match *node {
                Node::Var(i) if needed[id] => slot[id] = i as u32,
                Node::Const(c) if needed[id] => {
                    slot[id] = (vars + constants.len()) as u32;
                    constants.push(c);
                }
                _ => {}
            }
        }
        let base = vars + constants.len();
        // A product that only one sum reads is computed inside it.
        let fusable =
            |id: NodeId| matches!(self.nodes[id as usize], Node::Mul(..)) && uses[id as usize] == 1;
        let mut fused = vec![false; self.nodes.len()];
        for (id, node) in self.nodes.iter().enumerate() {
            if let Node::Add(a, b) = *node {
                if needed[id] {
                    if fusable(a) {
                        fused[a as usize] = true;
                    } else if fusable(b) {
                        fused[b as usize] = true;
                    }
                }
            }
        }
        let mut code = Vec::new();
        for (id, node) in self.nodes.iter().enumerate() {
            if !needed[id] || fused[id] || matches!(node, Node::Var(_) | Node::Const(_)) {
                continue;
            }
            let s = |c: NodeId| slot[c as usize];
            let product = |m: NodeId| match self.nodes[m as usize] {
                Node::Mul(x, y) => (slot[x as usize], slot[y as usize]),
                _ => unreachable!("only products are fused"),
            };
            let instr = match *node {
                Node::Add(a, b) if fused[a as usize] => {
                    let (x, y) = product(a);
                    Instr::MulAdd(x, y, s(b))
                }
                Node::Add(a, b) if fused[b as usize] => {
                    let (x, y) = product(b);
                    Instr::MulAdd(x, y, s(a))
                }
                Node::Neg(a) => Instr::Neg(s(a)),
                Node::Add(a, b) => Instr::Add(s(a), s(b)),
                Node::Sub(a, b) => Instr::Sub(s(a), s(b)),
                Node::Mul(a, b) => Instr::Mul(s(a), s(b)),
                Node::Div(a, b) => Instr::Div(s(a), s(b)),
                Node::PowI(a, n) => Instr::PowI(s(a), n),
                Node::PowF(a, c) => Instr::PowF(s(a), c),
                Node::Pow(a, b) => Instr::Pow(s(a), s(b)),
                Node::Call1(f, a) => Instr::Call1(f, s(a)),
                Node::Call2(f, a, b) => Instr::Call2(f, s(a), s(b)),
                Node::Var(_) | Node::Const(_) => unreachable!("registers of their own"),
            };
            slot[id] = (base + code.len()) as u32;
            code.push(instr);
        }
        if base + code.len() > MAX_TAPE {
            return Err(SymbolicError::TooLarge(base + code.len()));
        }
        Ok(Tape {
            outputs: outputs.iter().map(|o| slot[*o as usize]).collect(),
            vars,
            constants,
            code,
        })
    }
}

fn children(node: &Node) -> impl Iterator<Item = NodeId> {
    let (a, b) = match *node {
        Node::Const(_) | Node::Var(_) => (None, None),
        Node::Neg(a) | Node::PowI(a, _) | Node::PowF(a, _) | Node::Call1(_, a) => (Some(a), None),
        Node::Add(a, b)
        | Node::Sub(a, b)
        | Node::Mul(a, b)
        | Node::Div(a, b)
        | Node::Pow(a, b)
        | Node::Call2(_, a, b) => (Some(a), Some(b)),
    };
    a.into_iter().chain(b)
}

/// A number type a [`Tape`] can be evaluated over.
pub trait Scalar: Copy {
    fn constant(c: f64) -> Self;
    fn neg(self) -> Self;
    fn add(self, b: Self) -> Self;
    fn sub(self, b: Self) -> Self;
    fn mul(self, b: Self) -> Self;
    fn div(self, b: Self) -> Self;
    fn powi(self, n: i32) -> Self;
    fn powf(self, c: f64) -> Self;
    fn pow(self, b: Self) -> Self;
    fn call1(self, f: Func1) -> Self;
    fn call2(self, f: Func2, b: Self) -> Self;
}

impl Scalar for f64 {
    fn constant(c: f64) -> Self {
        c
    }
    fn neg(self) -> Self {
        -self
    }
    fn add(self, b: Self) -> Self {
        self + b
    }
    fn sub(self, b: Self) -> Self {
        self - b
    }
    fn mul(self, b: Self) -> Self {
        self * b
    }
    fn div(self, b: Self) -> Self {
        self / b
    }
    fn powi(self, n: i32) -> Self {
        f64::powi(self, n)
    }
    fn powf(self, c: f64) -> Self {
        crate::math::powf(self, c)
    }
    fn pow(self, b: Self) -> Self {
        crate::math::powf(self, b)
    }
    fn call1(self, f: Func1) -> Self {
        f64_call1(f, self)
    }
    fn call2(self, f: Func2, b: Self) -> Self {
        f64_call2(f, self, b)
    }
}

pub(crate) fn f64_call1(f: Func1, a: f64) -> f64 {
    crate::expr::call1(f, &a)
}

pub(crate) fn f64_call2(f: Func2, a: f64, b: f64) -> f64 {
    crate::expr::call2(f, &a, b)
}

/// One instruction of a [`Tape`]: its operands are registers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Instr {
    Neg(u32),
    Add(u32, u32),
    Sub(u32, u32),
    Mul(u32, u32),
    /// `a * b + c`, rounded twice as the product and the sum it fuses.
    MulAdd(u32, u32, u32),
    Div(u32, u32),
    PowI(u32, i32),
    PowF(u32, f64),
    Pow(u32, u32),
    Call1(Func1, u32),
    Call2(Func2, u32, u32),
}

/// Straight-line code over a register file: the variables first, then the
/// constants, then instruction `i` writes the register after them, reading earlier
/// ones. Constants and variables cost no instruction, and a product read by one sum
/// only is computed inside it.
#[derive(Clone, Debug, PartialEq)]
pub struct Tape {
    pub(crate) vars: usize,
    pub(crate) constants: Vec<f64>,
    pub(crate) code: Vec<Instr>,
    pub(crate) outputs: Vec<u32>,
}

impl Tape {
    /// Registers of the tape: its variables, its constants (each distinct one once)
    /// and its instructions (each distinct subexpression once).
    pub fn len(&self) -> usize {
        self.vars + self.constants.len() + self.code.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of values [`Tape::eval`] writes.
    pub fn outputs(&self) -> usize {
        self.outputs.len()
    }

    /// Writes the outputs at `vars` into `out` (in the order given to [`Graph::tape`]).
    pub fn eval<S: Scalar>(&self, vars: &[S], out: &mut [S]) {
        self.with_outputs(vars, |outputs| {
            for (k, o) in out.iter_mut().enumerate().take(self.outputs.len()) {
                *o = outputs.get(k);
            }
        })
    }

    /// Runs the tape at `vars` and hands its outputs to `read`, without copying them
    /// out. Allocation-free: the registers live in a fixed-size array on the stack.
    pub fn with_outputs<S: Scalar, R>(
        &self,
        vars: &[S],
        read: impl FnOnce(Outputs<'_, S>) -> R,
    ) -> R {
        // A register file sized to the tape, on the stack (`Graph::tape` refuses
        // tapes longer than MAX_TAPE): small tapes initialize a small array.
        match self.len() {
            0..=32 => self.run::<S, R, 32>(vars, read),
            33..=64 => self.run::<S, R, 64>(vars, read),
            65..=128 => self.run::<S, R, 128>(vars, read),
            129..=192 => self.run::<S, R, 192>(vars, read),
            193..=256 => self.run::<S, R, 256>(vars, read),
            257..=512 => self.run::<S, R, 512>(vars, read),
            513..=1024 => self.run::<S, R, 1024>(vars, read),
            _ => self.run::<S, R, MAX_TAPE>(vars, read),
        }
    }

    fn run<S: Scalar, R, const N: usize>(
        &self,
        vars: &[S],
        read: impl FnOnce(Outputs<'_, S>) -> R,
    ) -> R {
        let mut reg = [S::constant(0.0); N];
        reg[..self.vars].copy_from_slice(&vars[..self.vars]);
        let base = self.vars + self.constants.len();
        for (r, c) in reg[self.vars..base].iter_mut().zip(&self.constants) {
            *r = S::constant(*c);
        }
        for (i, instr) in self.code.iter().enumerate() {
            let r = |k: u32| reg[k as usize];
            reg[base + i] = match *instr {
                Instr::Neg(a) => r(a).neg(),
                Instr::Add(a, b) => r(a).add(r(b)),
                Instr::Sub(a, b) => r(a).sub(r(b)),
                Instr::Mul(a, b) => r(a).mul(r(b)),
                Instr::MulAdd(a, b, c) => r(a).mul(r(b)).add(r(c)),
                Instr::Div(a, b) => r(a).div(r(b)),
                Instr::PowI(a, n) => r(a).powi(n),
                Instr::PowF(a, c) => r(a).powf(c),
                Instr::Pow(a, b) => r(a).pow(r(b)),
                Instr::Call1(f, a) => r(a).call1(f),
                Instr::Call2(f, a, b) => r(a).call2(f, r(b)),
            };
        }
        read(Outputs {
            registers: &reg,
            outputs: &self.outputs,
        })
    }
}

/// The outputs of one run of a [`Tape`].
pub struct Outputs<'a, S> {
    registers: &'a [S],
    outputs: &'a [u32],
}

impl<S: Copy> Outputs<'_, S> {
    /// Output `k`, in the order given to [`Graph::tape`].
    pub fn get(&self, k: usize) -> S {
        self.registers[self.outputs[k] as usize]
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::expr::{Names, Smoothness};
    use num_dual::{hessian, Dual2DVec64};
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};

    /// Every operation and function that may be differentiated, over `a`, `b`, `c`
    /// (the JIT's tests run them too).
    pub(crate) const EVERY_DIFFERENTIABLE_OPERATION: [&str; 7] = [
        "a*b^2 - c/a + 3",
        "-a^3 + a^-2 + b^0.5 + c^a",
        "sin(a)*cos(b) + tan(c/4)",
        "exp(a*b) + ln(2 + c^2) + sqrt(1 + a^2)",
        "tanh(a - b) + atan2(b, a) + atan2(c + 2, 1)",
        "(a + b)*(a + b) - (a + b)^2 + a*b*c",
        "(a - 4)^2 + (b - 2.5)^2 - 0.7",
    ];

    fn compile(text: &str, smoothness: Smoothness) -> Program {
        let vars = ["a", "b", "c"].map(String::from);
        let names = Names {
            variables: &vars,
            constants: None,
            forbidden: &[],
        };
        Program::compile(text, &names, smoothness).unwrap()
    }

    /// Value, gradient and Hessian from one tape.
    fn derivatives(program: &Program) -> Tape {
        let mut g = Graph::new();
        let h = g.add_program(program);
        let grad: Vec<NodeId> = (0..3).map(|i| g.derivative(h, i).unwrap()).collect();
        let mut outputs = vec![h];
        outputs.extend(&grad);
        for k in 0..3 {
            for l in 0..3 {
                outputs.push(g.derivative(grad[k], l).unwrap());
            }
        }
        g.tape(&outputs).unwrap()
    }

    // Every operation and function that may be differentiated, against num-dual's
    // second-order duals at random points.
    #[test]
    fn value_gradient_and_hessian_match_autodiff_for_every_operation() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        for text in EVERY_DIFFERENTIABLE_OPERATION {
            let program = compile(text, Smoothness::Differentiable);
            let tape = derivatives(&program);
            for _ in 0..500 {
                let x: Vec<f64> = (0..3).map(|_| rng.random_range(0.2..2.0)).collect();
                let mut out = [0.0; 13];
                tape.eval(&x, &mut out);
                let (v, grad, hess) = hessian(
                    |v: nalgebra::DVector<Dual2DVec64>| program.eval(v.as_slice()),
                    &nalgebra::DVector::from_column_slice(&x),
                );
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + b.abs());
                assert!(close(out[0], v), "{text} at {x:?}: {} vs {v}", out[0]);
                for i in 0..3 {
                    assert!(close(out[1 + i], grad[i]), "{text} d/dx{i} at {x:?}");
                    for k in 0..3 {
                        assert!(
                            close(out[4 + 3 * i + k], hess[(i, k)]),
                            "{text} d2/dx{i}dx{k} at {x:?}: {} vs {}",
                            out[4 + 3 * i + k],
                            hess[(i, k)]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn equal_subexpressions_are_one_instruction_and_zeros_fold() {
        let mut g = Graph::new();
        let p = compile("(a - 4)^2 + (a - 4)^2", Smoothness::Differentiable);
        let h = g.add_program(&p);
        let t = g.tape(&[h]).unwrap();
        // Registers a, 4, a - 4, (a - 4)^2, the sum: the square is computed once.
        assert_eq!(t.len(), 5);
        // A product read by one sum only is computed in the sum's instruction: the
        // registers a, b, c and one instruction; read twice, it has its own.
        let p = g.add_program(&compile("a*b + c", Smoothness::Differentiable));
        let t = g.tape(&[p]).unwrap();
        assert_eq!(t.len(), 4);
        let mut out = [0.0];
        t.eval(&[2.0, 3.0, 0.5], &mut out);
        assert_eq!(out[0], 6.5);
        let twice = g.add_program(&compile("a*b + a*b*c", Smoothness::Differentiable));
        // a, b, c, a*b (read twice), and a*b + (a*b)*c fused.
        assert_eq!(g.tape(&[twice]).unwrap().len(), 5);
        // The derivative in a variable the expression does not read is the constant 0.
        let d = g.derivative(h, 2).unwrap();
        assert_eq!(g.node(d), Node::Const(0.0));
        // `x - x` is zero, `0 * x` is zero, `1 * x` is x.
        let q = g.add_program(&compile("b - b + 0*c + 1*a", Smoothness::Differentiable));
        assert_eq!(g.node(q), Node::Var(0));
    }

    #[test]
    fn functions_without_a_derivative_are_refused() {
        for (text, name) in [("abs(a)", "abs"), ("min(a, b)", "min"), ("wrap(a)", "wrap")] {
            let mut g = Graph::new();
            let h = g.add_program(&compile(text, Smoothness::Any));
            assert_eq!(
                g.derivative(h, 0),
                Err(SymbolicError::NotDifferentiable(name))
            );
        }
    }

    #[test]
    fn a_tape_over_the_limit_is_refused() {
        let mut g = Graph::new();
        let mut acc = g.var(0);
        for i in 0..MAX_TAPE {
            let c = g.constant(i as f64 + 0.5);
            let t = g.mul(acc, c);
            acc = g.call1(Func1::Sin, t);
        }
        assert!(matches!(g.tape(&[acc]), Err(SymbolicError::TooLarge(_))));
    }
}
