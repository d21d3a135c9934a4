//! Any text as an expression of a scenario file: refused with an error (never a
//! panic or an overflow), or a program that evaluates at any state without one; its
//! graph, derivatives and tape build or are refused, and the tape's machine code
//! (the JIT, cbfd's unsafe code) gives the interpreter's bits.
#![no_main]
use cbfd_core::expr::{Names, Program, Smoothness};
use cbfd_core::jit::CompiledTape;
use cbfd_core::symbolic::Graph;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let states: Vec<String> = ["x1", "x2", "theta"].map(String::from).to_vec();
    let names = Names {
        variables: &states,
        constants: None,
        forbidden: &[],
    };
    let points = [[0.5, -2.0, 7.0], [f64::NAN, f64::INFINITY, -0.0]];
    for smoothness in [Smoothness::Any, Smoothness::Differentiable] {
        let Ok(p) = Program::compile(text, &names, smoothness) else {
            continue;
        };
        for x in &points {
            let _: f64 = p.eval(x);
        }
        let mut g = Graph::new();
        let id = g.add_program(&p);
        let mut outputs = vec![id];
        for i in 0..3 {
            if let Ok(d) = g.derivative(id, i) {
                outputs.push(d);
            }
        }
        let Ok(tape) = g.tape(&outputs) else {
            continue;
        };
        let code = CompiledTape::new(tape.clone());
        for x in &points {
            let mut interpreted = vec![0.0; outputs.len()];
            tape.eval(x, &mut interpreted);
            code.with_outputs(x, |compiled| {
                for (a, b) in compiled.iter().zip(&interpreted) {
                    assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
                }
            });
        }
    }
});
