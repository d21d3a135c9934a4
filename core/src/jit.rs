//! A [`Tape`] over `f64` compiled to machine code with Cranelift, once, when a model is
//! loaded: one straight-line function that reads the variables and writes the outputs,
//! every register an SSA value (none stored, none zeroed per call).
//!
//! It computes what [`Tape::eval`] computes, bit for bit: the same operations in the
//! same order, a fused product still rounded twice, and every function other than the
//! square root (correctly rounded on both sides) called through the one Rust function
//! that the interpreter calls; a sine and a cosine of one register are one `sincos`
//! call, whose bits are those of the two (`core/tests/libm.rs`). Tests hold the two
//! equal on every shipped scenario.
//!
//! All of the JIT's `unsafe` code is here: the call into the generated code and the
//! release of its memory. A host that Cranelift does not target keeps the
//! interpreter ([`CompiledTape::is_native`] says which one runs).

use crate::expr::{Func1, Func2};
use crate::symbolic::{f64_call1, f64_call2, Instr, Tape};
use cranelift_codegen::ir::{
    types, AbiParam, InstBuilder, MemFlags, Signature, StackSlotData, StackSlotKind, Value,
};
use cranelift_codegen::settings::{self, Configurable};
use cranelift_frontend::{FunctionBuilder, FunctionBuilderContext};
use cranelift_jit::{JITBuilder, JITModule};
use cranelift_module::{default_libcall_names, Linkage, Module};
use std::mem::MaybeUninit;
use std::sync::Arc;

/// The generated function: variables in, outputs out.
type RowsFn = unsafe extern "C" fn(*const f64, *mut f64);

/// A tape with its machine code (when the host has a Cranelift backend).
#[derive(Clone)]
pub struct CompiledTape {
    tape: Tape,
    native: Option<Native>,
}

#[derive(Clone)]
struct Native {
    function: RowsFn,
    /// Keeps the code alive as long as any copy of the function pointer.
    _code: Arc<Code>,
}

/// The memory of one compiled module, freed when the last [`CompiledTape`] goes.
struct Code(Option<JITModule>);

// SAFETY: after `finalize_definitions` the module is never touched again: its code is
// immutable, executable memory that any thread may run, and it is freed only in `drop`,
// when no copy of the function pointer is left.
unsafe impl Send for Code {}
unsafe impl Sync for Code {}

impl Drop for Code {
    fn drop(&mut self) {
        if let Some(module) = self.0.take() {
            // SAFETY: `Code` is shared by every `Native` that holds the function pointer,
            // so the last of them is being dropped and nothing can call into it again.
            unsafe { module.free_memory() };
        }
    }
}

impl std::fmt::Debug for CompiledTape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CompiledTape")
            .field("tape", &self.tape)
            .field("native", &self.native.is_some())
            .finish()
    }
}

impl PartialEq for CompiledTape {
    /// Two compiled tapes are equal when their tapes are: the code is a function of it.
    fn eq(&self, other: &Self) -> bool {
        self.tape == other.tape
    }
}

impl CompiledTape {
    /// Compiles `tape` for this host; where Cranelift cannot, the tape is interpreted.
    pub fn new(tape: Tape) -> Self {
        let native = compile(&tape).ok();
        CompiledTape { tape, native }
    }

    /// The tape this code was made from (intervals evaluate it).
    pub fn tape(&self) -> &Tape {
        &self.tape
    }

    /// Whether machine code runs (else the interpreter).
    pub fn is_native(&self) -> bool {
        self.native.is_some()
    }

    /// Runs the tape at `vars` and hands `read` its outputs, in the tape's order.
    /// Allocation-free: the outputs live on the stack, sized to the tape.
    ///
    /// Panics if `vars` is shorter than the tape's variables.
    pub fn with_outputs<R>(&self, vars: &[f64], read: impl FnOnce(&[f64]) -> R) -> R {
        assert!(
            vars.len() >= self.tape.vars,
            "the tape reads {} variables, given {}",
            self.tape.vars,
            vars.len()
        );
        match self.tape.outputs() {
            0..=16 => self.run::<R, 16>(vars, read),
            17..=64 => self.run::<R, 64>(vars, read),
            65..=256 => self.run::<R, 256>(vars, read),
            _ => self.run::<R, { MAX_OUTPUTS }>(vars, read),
        }
    }

    fn run<R, const N: usize>(&self, vars: &[f64], read: impl FnOnce(&[f64]) -> R) -> R {
        let outputs = self.tape.outputs();
        // The code writes every output into `out`: never more than it holds
        // (`Graph::tape` refuses more than `MAX_OUTPUTS`).
        assert!(outputs <= N, "a tape of {outputs} outputs, a buffer of {N}");
        let mut out = [MaybeUninit::<f64>::uninit(); N];
        match &self.native {
            Some(native) => {
                // SAFETY: the function reads `tape.vars` values from its first pointer
                // (checked above) and writes exactly `outputs <= N` values through its
                // second (it was generated so), and touches nothing else.
                unsafe { (native.function)(vars.as_ptr(), out.as_mut_ptr().cast::<f64>()) };
            }
            None => self.tape.with_outputs(vars, |o| {
                for (k, slot) in out[..outputs].iter_mut().enumerate() {
                    slot.write(o.get(k));
                }
            }),
        }
        // SAFETY: both branches above wrote the first `outputs` entries.
        let written = unsafe { std::slice::from_raw_parts(out.as_ptr().cast::<f64>(), outputs) };
        read(written)
    }
}

/// The most outputs a tape of [`crate::symbolic::MAX_TAPE`] registers can name.
const MAX_OUTPUTS: usize = crate::symbolic::MAX_TAPE;

/// The tape as machine code, or why not (then the interpreter runs it).
fn compile(tape: &Tape) -> Result<Native, String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let mut flags = settings::builder();
    flags.set("opt_level", "speed").map_err(|e| err(&e))?;
    let isa = cranelift_native::builder()
        .map_err(|e| err(&e))?
        .finish(settings::Flags::new(flags))
        .map_err(|e| err(&e))?;
    let mut module = JITModule::new(JITBuilder::with_isa(isa, default_libcall_names()));
    let pointer = module.target_config().pointer_type();
    let mut context = module.make_context();
    context.func.signature.params.push(AbiParam::new(pointer));
    context.func.signature.params.push(AbiParam::new(pointer));
    let mut builder_context = FunctionBuilderContext::new();
    let mut b = FunctionBuilder::new(&mut context.func, &mut builder_context);
    let block = b.create_block();
    b.append_block_params_for_function_params(block);
    b.switch_to_block(block);
    b.seal_block(block);
    let (vars_ptr, out_ptr) = (b.block_params(block)[0], b.block_params(block)[1]);

    // Calls into Rust through their addresses (no symbol lookup).
    let signature = |params: &[types::Type]| {
        let mut s = Signature::new(module.isa().default_call_conv());
        s.params.extend(params.iter().map(|t| AbiParam::new(*t)));
        s.returns.push(AbiParam::new(types::F64));
        s
    };
    let unary = b.import_signature(signature(&[types::F64]));
    let binary = b.import_signature(signature(&[types::F64, types::F64]));
    let mut both = Signature::new(module.isa().default_call_conv());
    both.params
        .extend([AbiParam::new(types::F64), AbiParam::new(pointer)]);
    let sin_and_cos = b.import_signature(both);

    // A sine and a cosine of one register are one `sincos` call (the same bits as the
    // two calls: one argument reduction, the same kernels), written to this slot.
    let mut wanted: std::collections::HashMap<u32, [bool; 2]> = Default::default();
    for instr in &tape.code {
        match *instr {
            Instr::Call1(Func1::Sin, a) => wanted.entry(a).or_default()[0] = true,
            Instr::Call1(Func1::Cos, a) => wanted.entry(a).or_default()[1] = true,
            _ => {}
        }
    }
    let paired = |a: u32| wanted.get(&a) == Some(&[true, true]);
    let slot = b.create_sized_stack_slot(StackSlotData::new(StackSlotKind::ExplicitSlot, 16, 3));
    let mut sin_cos_of: std::collections::HashMap<u32, (Value, Value)> = Default::default();

    let flags = MemFlags::trusted();
    let mut reg: Vec<Value> = Vec::with_capacity(tape.len());
    for i in 0..tape.vars {
        reg.push(b.ins().load(types::F64, flags, vars_ptr, (8 * i) as i32));
    }
    for c in &tape.constants {
        reg.push(b.ins().f64const(*c));
    }
    for instr in &tape.code {
        let r = |k: u32| reg[k as usize];
        let call = |b: &mut FunctionBuilder, sig, address: usize, args: &[Value]| {
            let callee = b.ins().iconst(pointer, address as i64);
            let inst = b.ins().call_indirect(sig, callee, args);
            b.inst_results(inst)[0]
        };
        let v = match *instr {
            Instr::Neg(a) => b.ins().fneg(r(a)),
            Instr::Add(a, c) => b.ins().fadd(r(a), r(c)),
            Instr::Sub(a, c) => b.ins().fsub(r(a), r(c)),
            Instr::Mul(a, c) => b.ins().fmul(r(a), r(c)),
            Instr::MulAdd(a, c, d) => {
                let p = b.ins().fmul(r(a), r(c));
                b.ins().fadd(p, r(d))
            }
            Instr::Div(a, c) => b.ins().fdiv(r(a), r(c)),
            Instr::Call1(Func1::Sqrt, a) => b.ins().sqrt(r(a)),
            Instr::Call1(f @ (Func1::Sin | Func1::Cos), a) if paired(a) => {
                let (sin, cos) = match sin_cos_of.get(&a) {
                    Some(pair) => *pair,
                    None => {
                        let at = b.ins().stack_addr(pointer, slot, 0);
                        let callee = b.ins().iconst(pointer, SIN_COS as usize as i64);
                        b.ins().call_indirect(sin_and_cos, callee, &[r(a), at]);
                        let pair = (
                            b.ins().stack_load(types::F64, slot, 0),
                            b.ins().stack_load(types::F64, slot, 8),
                        );
                        sin_cos_of.insert(a, pair);
                        pair
                    }
                };
                if f == Func1::Sin {
                    sin
                } else {
                    cos
                }
            }
            Instr::Call1(f, a) => call(&mut b, unary, unary_fn(f) as usize, &[r(a)]),
            Instr::Call2(f, a, c) => call(&mut b, binary, binary_fn(f) as usize, &[r(a), r(c)]),
            Instr::PowI(a, n) => powi_inline(&mut b, r(a), n),
            Instr::PowF(a, c) => {
                let c = b.ins().f64const(c);
                call(&mut b, binary, POWF as usize, &[r(a), c])
            }
            Instr::Pow(a, c) => call(&mut b, binary, POWF as usize, &[r(a), r(c)]),
        };
        reg.push(v);
    }
    for (k, o) in tape.outputs.iter().enumerate() {
        b.ins()
            .store(flags, reg[*o as usize], out_ptr, (8 * k) as i32);
    }
    b.ins().return_(&[]);
    b.finalize();

    let id = module
        .declare_function("rows", Linkage::Export, &context.func.signature)
        .map_err(|e| err(&e))?;
    module
        .define_function(id, &mut context)
        .map_err(|e| err(&e))?;
    module.clear_context(&mut context);
    module.finalize_definitions().map_err(|e| err(&e))?;
    let address = module.get_finalized_function(id);
    // SAFETY: the function was declared with the signature `RowsFn` has (two pointers,
    // no result, the host's default calling convention).
    let function = unsafe { std::mem::transmute::<*const u8, RowsFn>(address) };
    Ok(Native {
        function,
        _code: Arc::new(Code(Some(module))),
    })
}

/// `a^n` by the products `f64::powi` takes (compiler-rt's `__powidf2`: square and
/// multiply from the lowest bit, a reciprocal for `n < 0`), so the bits are the same.
fn powi_inline(b: &mut FunctionBuilder, a: Value, n: i32) -> Value {
    let mut bits = n.unsigned_abs();
    let (mut base, mut acc): (Value, Option<Value>) = (a, None);
    loop {
        if bits & 1 == 1 {
            // `1 * base` is exact: the first factor is the base itself.
            acc = Some(match acc {
                None => base,
                Some(r) => b.ins().fmul(r, base),
            });
        }
        bits >>= 1;
        if bits == 0 {
            break;
        }
        base = b.ins().fmul(base, base);
    }
    let value = match acc {
        Some(r) => r,
        None => b.ins().f64const(1.0),
    };
    if n < 0 {
        let one = b.ins().f64const(1.0);
        b.ins().fdiv(one, value)
    } else {
        value
    }
}

// The functions the generated code calls: the interpreter's own, so both round alike.

extern "C" fn powf(a: f64, b: f64) -> f64 {
    crate::math::powf(a, b)
}
const POWF: extern "C" fn(f64, f64) -> f64 = powf;

/// Writes `sin a` and `cos a` to `out[0]` and `out[1]`: the interpreter's `sin` and
/// `cos`, bit for bit (`libm::sincos` reduces once and runs their kernels).
extern "C" fn sin_cos(a: f64, out: *mut f64) {
    let (s, c) = crate::math::sin_cos(a);
    // SAFETY: the generated code passes a 16-byte, 8-aligned stack slot of its own.
    unsafe {
        out.write(s);
        out.add(1).write(c);
    }
}
const SIN_COS: extern "C" fn(f64, *mut f64) = sin_cos;

macro_rules! unary_fns {
    ($($name:ident => $f:ident),* $(,)?) => {
        $(extern "C" fn $name(a: f64) -> f64 { f64_call1(Func1::$f, a) })*
        fn unary_fn(f: Func1) -> extern "C" fn(f64) -> f64 {
            match f { $(Func1::$f => $name,)* }
        }
    };
}
unary_fns!(sin => Sin, cos => Cos, tan => Tan, exp => Exp, ln => Ln, sqrt => Sqrt,
    tanh => Tanh, abs => Abs, wrap => Wrap);

macro_rules! binary_fns {
    ($($name:ident => $f:ident),* $(,)?) => {
        $(extern "C" fn $name(a: f64, b: f64) -> f64 { f64_call2(Func2::$f, a, b) })*
        fn binary_fn(f: Func2) -> extern "C" fn(f64, f64) -> f64 {
            match f { $(Func2::$f => $name,)* }
        }
    };
}
binary_fns!(atan2 => Atan2, min => Min, max => Max);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expr::{Names, Program, Smoothness};
    use crate::symbolic::tests::EVERY_DIFFERENTIABLE_OPERATION;
    use crate::symbolic::Graph;
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};

    // Several outputs may name one register, so a tape of few registers could ask for
    // more outputs than the stack buffer holds: `Graph::tape` refuses them, and the
    // largest tape it accepts runs, its outputs all equal.
    #[test]
    fn a_tape_with_more_outputs_than_the_buffer_is_refused() {
        use crate::symbolic::{SymbolicError, MAX_TAPE};
        let mut g = Graph::new();
        let x = g.var(0);
        let one = g.constant(1.0);
        let y = g.add(x, one);
        assert_eq!(
            g.tape(&vec![y; 3000]).unwrap_err(),
            SymbolicError::TooManyOutputs(3000)
        );
        let tape = g.tape(&vec![y; MAX_TAPE]).unwrap();
        let code = CompiledTape::new(tape);
        assert!(code.is_native());
        let all_equal = code.with_outputs(&[2.0], |o| {
            o.len() == MAX_TAPE && o.iter().all(|v| *v == 3.0)
        });
        assert!(all_equal);
    }

    // Every operation and function, with their derivatives, equal bit for bit to the
    // interpreter at random points (and at points where they are not finite).
    #[test]
    fn machine_code_equals_the_interpreter_bit_for_bit() {
        let vars = ["a", "b", "c"].map(String::from);
        let names = Names {
            variables: &vars,
            constants: None,
            forbidden: &[],
        };
        // The functions with no derivative as well.
        let non_smooth = "abs(a - b) + min(a, c) + max(b, c) + wrap(7*a)";
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        for text in EVERY_DIFFERENTIABLE_OPERATION
            .into_iter()
            .chain([non_smooth])
        {
            let program = Program::compile(text, &names, Smoothness::Any).unwrap();
            let mut g = Graph::new();
            let h = g.add_program(&program);
            let mut outputs = vec![h];
            // Derivatives where they exist (the non-smooth functions have none).
            for i in 0..3 {
                if let Ok(d) = g.derivative(h, i) {
                    outputs.push(d);
                }
            }
            let tape = g.tape(&outputs).unwrap();
            let compiled = CompiledTape::new(tape.clone());
            assert!(compiled.is_native(), "this host has a Cranelift backend");
            let mut points: Vec<[f64; 3]> = (0..2000)
                .map(|_| std::array::from_fn(|_| rng.random_range(-3.0..3.0)))
                .collect();
            points.push([0.0, -0.0, 0.0]);
            points.push([f64::NAN, 1.0, f64::INFINITY]);
            for x in points {
                let mut expected = vec![0.0; tape.outputs()];
                tape.eval(&x, &mut expected);
                compiled.with_outputs(&x, |got| {
                    for (k, (a, b)) in got.iter().zip(&expected).enumerate() {
                        assert!(
                            a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                            "{text}, output {k} at {x:?}: {a} compiled, {b} interpreted"
                        );
                    }
                });
            }
        }
    }

    #[test]
    fn copies_share_the_code_and_outlive_the_original() {
        let mut g = Graph::new();
        let (a, b) = (g.var(0), g.var(1));
        let s = g.call1(Func1::Sin, a);
        let p = g.mul(s, b);
        let compiled = CompiledTape::new(g.tape(&[p, s]).unwrap());
        let copy = compiled.clone();
        drop(compiled);
        let handle = std::thread::spawn(move || copy.with_outputs(&[0.5, 2.0], |o| o.to_vec()));
        let out = handle.join().unwrap();
        assert_eq!(out, vec![0.5f64.sin() * 2.0, 0.5f64.sin()]);
    }
}
