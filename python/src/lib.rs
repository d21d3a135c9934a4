//! `cbfd._cbfd`: the Python module over cbfd's own crates. Every number comes from the
//! code the CLI and the daemon run (the model's rows, the expert's QP, the `f32`
//! kernel, the one stepper, the daemon's wire); this crate only converts arrays,
//! checks them and releases the GIL around batches. `cbfd/__init__.py` re-exports it.

use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::limits::*;
use cbfd_core::model::Model;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::{ExpertPolicy, PolicyKind};
use cbfd_core::simulate::Stepper;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

create_exception!(
    cbfd,
    ScenarioError,
    PyValueError,
    "A scenario that does not load; the message names the key (and the column)."
);

/// Runs `f`, turning a Rust panic into a Python `RuntimeError`: none crosses into
/// Python as an abort.
fn guarded<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(e) => {
            let what = e
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| e.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            Err(PyRuntimeError::new_err(format!(
                "cbfd: internal error: {what}"
            )))
        }
    }
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// An argument cbfd's own parser refused, named as the CLI names it.
fn argument_error(name: &str, e: cbfd_core::Error) -> PyErr {
    match e {
        cbfd_core::Error::Argument { message, .. } => {
            value_error(format!("argument `{name}`: {message}"))
        }
        other => value_error(format!("argument `{name}`: {other}")),
    }
}

/// States from Python: one of shape `(n,)` or a batch `(N, n)`, float64, finite.
struct States {
    data: Vec<f64>,
    count: usize,
    batched: bool,
}

fn states(py: Python<'_>, x: &Bound<'_, PyAny>, name: &str, n: usize) -> PyResult<States> {
    let array: PyReadonlyArrayDyn<'_, f64> = match x.extract() {
        Ok(a) => a,
        Err(_) => {
            let np = py.import("numpy")?;
            let converted = np.call_method1("asarray", (x, "float64")).map_err(|e| {
                value_error(format!("argument `{name}`: not an array of numbers ({e})"))
            })?;
            converted
                .extract()
                .map_err(|e| value_error(format!("argument `{name}`: {e}")))?
        }
    };
    let shape = array.shape().to_vec();
    let (count, batched) = match shape.as_slice() {
        [k] if *k == n => (1, false),
        [rows, k] if *k == n => (*rows, true),
        _ => {
            return Err(value_error(format!(
                "argument `{name}`: expected shape ({n},) or (N, {n}), got {shape:?}"
            )))
        }
    };
    // A C-contiguous array is one copy; any other layout goes element by element.
    let data: Vec<f64> = match array.as_slice() {
        Ok(contiguous) => contiguous.to_vec(),
        Err(_) => array.as_array().iter().copied().collect(),
    };
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        let at = if batched {
            format!("[{}, {}]", i / n, i % n)
        } else {
            format!("[{i}]")
        };
        return Err(value_error(format!(
            "argument `{name}`: entry {at} is {} (states must be finite)",
            data[i]
        )));
    }
    Ok(States {
        data,
        count,
        batched,
    })
}

/// `width` numbers per state, as `(width,)` or `(N, width)`.
fn per_state<'py>(
    py: Python<'py>,
    values: Vec<f64>,
    s: &States,
    width: usize,
) -> Bound<'py, PyAny> {
    if s.batched {
        Array2::from_shape_vec((s.count, width), values)
            .expect("one row per state")
            .into_pyarray(py)
            .into_any()
    } else {
        Array1::from_vec(values).into_pyarray(py).into_any()
    }
}

/// The fewest states a parallel task of a batch takes.
const STATES_PER_TASK: usize = 256;

/// Runs `f` on every state (in parallel, without the GIL, for a batch), each writing
/// `width` numbers.
fn map_states(
    py: Python<'_>,
    s: &States,
    n: usize,
    width: usize,
    f: impl Fn(&[f64], &mut [f64]) + Sync + Send,
) -> Vec<f64> {
    if width == 0 || s.count == 0 {
        return Vec::new();
    }
    let mut out = vec![0.0; s.count * width];
    if s.count == 1 {
        f(&s.data, &mut out[..width]);
        return out;
    }
    py.detach(|| {
        // A few hundred states per task: the split costs less than the states.
        out.par_chunks_mut(width)
            .zip(s.data.par_chunks(n))
            .with_min_len(STATES_PER_TASK)
            .for_each(|(o, x)| f(x, &mut o[..width]));
    });
    out
}

/// A scenario file, loaded and validated as the CLI does.
#[pyclass(frozen, module = "cbfd")]
struct Scenario {
    inner: cbfd_core::Scenario,
    exact: ExpertPolicy,
    clarabel: ExpertPolicy,
    nominal: ExpertPolicy,
}

impl Scenario {
    fn wrap(inner: cbfd_core::Scenario) -> PyResult<Scenario> {
        let model = inner.model.clone();
        let expert = |k| ExpertPolicy::new(model.clone(), k).map_err(value_error);
        Ok(Scenario {
            exact: expert(PolicyKind::Exact)?,
            clarabel: expert(PolicyKind::Qp)?,
            nominal: expert(PolicyKind::NominalQp)?,
            inner,
        })
    }

    fn model(&self) -> &Arc<Model> {
        &self.inner.model
    }

    fn dims(&self) -> (usize, usize, usize) {
        let s = &self.model().system;
        (s.n(), s.m(), self.model().barriers.len())
    }

    fn u_ref(
        &self,
        py: Python<'_>,
        u_ref: Option<&Bound<'_, PyAny>>,
        s: &States,
    ) -> PyResult<Option<States>> {
        let m = self.model().system.m();
        let Some(u) = u_ref else { return Ok(None) };
        let u = states(py, u, "u_ref", m)?;
        if u.count != s.count || u.batched != s.batched {
            return Err(value_error(format!(
                "argument `u_ref`: expected one control per state ({} of {m}), got {}",
                s.count, u.count
            )));
        }
        Ok(Some(u))
    }

    /// The expert's QP at every state (in parallel, the GIL released, for a batch),
    /// against `u_ref` or the scenario's reference: per state `u` (m values), and with
    /// `details` its status code and slack.
    fn solved(
        &self,
        py: Python<'_>,
        s: &States,
        u_ref: Option<&States>,
        expert: &ExpertPolicy,
        details: bool,
    ) -> Vec<f64> {
        let model = self.model();
        let (n, m) = (model.system.n(), model.system.m());
        let width = if details { m + 2 } else { m };
        let solve_one = |x: &[f64], r: Option<&[f64]>, o: &mut [f64]| {
            let mut nominal = [0.0; MAX_INPUTS];
            match r {
                Some(r) => nominal[..m].copy_from_slice(r),
                None => model.reference.control(x, &mut nominal),
            }
            let (status, rows) = expert.solve(x, &nominal[..m], &mut o[..m]);
            if details {
                o[m] = cbfd_daemon::wire::status_code(status) as f64;
                o[m + 1] = rows.violation(&o[..m]);
            }
        };
        match u_ref {
            None => map_states(py, s, n, width, |x, o| solve_one(x, None, o)),
            Some(r) => {
                let mut out = vec![0.0; s.count * width];
                let body = |(o, (x, r)): (&mut [f64], (&[f64], &[f64]))| solve_one(x, Some(r), o);
                if s.count == 1 {
                    body((&mut out[..], (&s.data[..], &r.data[..])));
                } else {
                    py.detach(|| {
                        out.par_chunks_mut(width)
                            .zip(s.data.par_chunks(n).zip(r.data.par_chunks(m)))
                            .with_min_len(STATES_PER_TASK)
                            .for_each(body)
                    });
                }
                out
            }
        }
    }
}

fn bounds<'py>(
    py: Python<'py>,
    b: &cbfd_core::system::BoxSet,
) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
    (
        Array1::from_vec(b.lower().to_vec())
            .into_pyarray(py)
            .into_any(),
        Array1::from_vec(b.upper().to_vec())
            .into_pyarray(py)
            .into_any(),
    )
}

/// The expert's answer: the control, the QP status and the largest row violation
/// (0 where the rows are met).
#[pyclass(frozen, module = "cbfd", get_all)]
struct Solution {
    u: Py<PyAny>,
    status: Py<PyAny>,
    slack: Py<PyAny>,
}

#[pymethods]
impl Solution {
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        Ok(format!(
            "Solution(u={}, status={}, slack={})",
            self.u.bind(py).repr()?,
            self.status.bind(py).repr()?,
            self.slack.bind(py).repr()?
        ))
    }
}

#[pymethods]
impl Scenario {
    /// Loads a scenario file; a bad one raises `ScenarioError` naming the key.
    #[new]
    fn new(path: PathBuf) -> PyResult<Scenario> {
        guarded(|| {
            let inner = cbfd_core::Scenario::from_file(&path)
                .map_err(|e| ScenarioError::new_err(format!("{}: {e}", path.display())))?;
            Scenario::wrap(inner)
        })
    }

    /// A scenario from the text of a scenario file.
    #[staticmethod]
    fn from_toml(text: &str) -> PyResult<Scenario> {
        guarded(|| {
            let inner = cbfd_core::Scenario::from_toml(text)
                .map_err(|e| ScenarioError::new_err(e.to_string()))?;
            Scenario::wrap(inner)
        })
    }

    #[getter]
    fn name(&self) -> String {
        self.model().name.clone()
    }
    #[getter]
    fn n(&self) -> usize {
        self.dims().0
    }
    #[getter]
    fn m(&self) -> usize {
        self.dims().1
    }
    #[getter]
    fn dt(&self) -> f64 {
        self.model().dt
    }
    /// Steps of an episode (the scenario's horizon).
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.run.horizon
    }
    #[getter]
    fn state_names(&self) -> Vec<String> {
        self.model().state_names()
    }
    #[getter]
    fn input_names(&self) -> Vec<String> {
        self.model().input_names()
    }
    #[getter]
    fn barrier_names(&self) -> Vec<String> {
        self.model()
            .barriers
            .iter()
            .map(|b| b.name.clone())
            .collect()
    }
    #[getter]
    fn x0_bounds<'py>(&self, py: Python<'py>) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        bounds(py, &self.model().initial)
    }
    /// `None` when `u` is unbounded.
    #[getter]
    fn u_bounds<'py>(&self, py: Python<'py>) -> Option<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        self.model().system.u_box.as_ref().map(|b| bounds(py, b))
    }
    #[getter]
    fn w_bounds<'py>(&self, py: Python<'py>) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        bounds(py, &self.model().system.w_box)
    }
    /// The goal as `(state indices, centre, radius squared)`, or `None`.
    #[getter]
    fn goal(&self) -> Option<(Vec<usize>, Vec<f64>, f64)> {
        self.model()
            .goal
            .as_ref()
            .map(|g| (g.states.clone(), g.center.clone(), g.radius_sq))
    }
    /// The scenario's hash, which a weights file is bound to.
    #[getter]
    fn hash(&self) -> String {
        format!("{:016x}", self.model().hash)
    }

    /// Barrier values `h_i(x)`: `(k,)`, or `(N, k)` for a batch.
    fn h<'py>(&self, py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        guarded(|| {
            let (n, _, k) = self.dims();
            let s = states(py, x, "x", n)?;
            let model = self.model();
            let out = map_states(py, &s, n, k, |x, o| {
                model.for_each_row(x, |i, row| o[i] = row.h)
            });
            Ok(per_state(py, out, &s, k))
        })
    }

    /// The robust rows `A u >= b` at `x`: `A` `(k, m)` and `b` `(k,)`, batched
    /// `(N, k, m)` and `(N, k)`.
    fn rows<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        guarded(|| {
            let (n, m, k) = self.dims();
            let s = states(py, x, "x", n)?;
            let model = self.model();
            let out = map_states(py, &s, n, k * (m + 1), |x, o| {
                let rows = model.rows(x, true);
                for (i, c) in rows.rows().iter().enumerate() {
                    o[i * m..(i + 1) * m].copy_from_slice(&c.a[..m]);
                    o[k * m + i] = c.b;
                }
            });
            let (mut a, mut b) = (
                Vec::with_capacity(s.count * k * m),
                Vec::with_capacity(s.count * k),
            );
            for chunk in out.chunks(k * (m + 1)) {
                a.extend_from_slice(&chunk[..k * m]);
                b.extend_from_slice(&chunk[k * m..]);
            }
            if s.batched {
                let a = Array3::from_shape_vec((s.count, k, m), a).expect("rows");
                Ok((a.into_pyarray(py).into_any(), per_state(py, b, &s, k)))
            } else {
                let a = Array2::from_shape_vec((k, m), a).expect("rows");
                Ok((a.into_pyarray(py).into_any(), per_state(py, b, &s, k)))
            }
        })
    }

    /// The scenario's reference control `u_ref(x)`.
    fn reference<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        guarded(|| {
            let (n, m, _) = self.dims();
            let s = states(py, x, "x", n)?;
            let model = self.model();
            let out = map_states(py, &s, n, m, |x, o| model.reference.control(x, o));
            Ok(per_state(py, out, &s, m))
        })
    }

    /// The exact robust expert QP (the `exact` policy): `u`, `(m,)` or `(N, m)`. With
    /// `u_ref`, the QP filters that control instead of the scenario's reference.
    #[pyo3(signature = (x, u_ref=None))]
    fn expert<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u_ref: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        guarded(|| {
            let (n, m, _) = self.dims();
            let s = states(py, x, "x", n)?;
            let u_ref = self.u_ref(py, u_ref, &s)?;
            // The controls alone: no status names or slacks made only to be dropped.
            let u = self.solved(py, &s, u_ref.as_ref(), &self.exact, false);
            Ok(per_state(py, u, &s, m))
        })
    }

    /// The expert QP with its status and slack. `solver`: `exact` (closed form, the
    /// active-set enumeration for several inputs) or `clarabel`; `robust=False` drops
    /// the disturbance (the standard HOCBF, by Clarabel).
    #[pyo3(signature = (x, u_ref=None, solver="exact", robust=true))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u_ref: Option<&Bound<'py, PyAny>>,
        solver: &str,
        robust: bool,
    ) -> PyResult<Solution> {
        guarded(|| {
            let (n, m, _) = self.dims();
            let expert = match (solver, robust) {
                ("exact", true) => &self.exact,
                ("clarabel", true) => &self.clarabel,
                ("clarabel", false) => &self.nominal,
                ("exact", false) => {
                    return Err(value_error(
                        "argument `solver`: the non-robust QP is solved by `clarabel`",
                    ))
                }
                (other, _) => {
                    return Err(value_error(format!(
                        "argument `solver`: unknown solver `{other}` (exact, clarabel)"
                    )))
                }
            };
            let s = states(py, x, "x", n)?;
            let u_ref = self.u_ref(py, u_ref, &s)?;
            let out = self.solved(py, &s, u_ref.as_ref(), expert, true);
            let width = m + 2;
            let status_name = |code: f64| cbfd_daemon::wire::status_from_code(code as u32).as_str();
            let u: Vec<f64> = out
                .chunks(width)
                .flat_map(|c| c[..m].iter().copied())
                .collect();
            let slack: Vec<f64> = out.chunks(width).map(|c| c[m + 1]).collect();
            let statuses: Vec<&str> = out.chunks(width).map(|c| status_name(c[m])).collect();
            let (status, slack_obj): (Py<PyAny>, Py<PyAny>) = if s.batched {
                (
                    statuses.into_pyobject(py)?.into_any().unbind(),
                    Array1::from_vec(slack).into_pyarray(py).into_any().unbind(),
                )
            } else {
                (
                    statuses[0].into_pyobject(py)?.into_any().unbind(),
                    slack[0].into_pyobject(py)?.into_any().unbind(),
                )
            };
            Ok(Solution {
                u: per_state(py, u, &s, m).unbind(),
                status,
                slack: slack_obj,
            })
        })
    }

    /// One input: the controls in `U` that meet every robust row, `(lo, hi)` (an
    /// unbounded side is infinite), or `None` when there is none.
    fn safe_window(&self, py: Python<'_>, x: &Bound<'_, PyAny>) -> PyResult<Option<(f64, f64)>> {
        guarded(|| {
            let (n, m, _) = self.dims();
            if m != 1 {
                return Err(value_error(format!(
                    "safe_window: the scenario has {m} inputs; the window is for one"
                )));
            }
            let s = states(py, x, "x", n)?;
            if s.batched {
                return Err(value_error("argument `x`: safe_window takes one state"));
            }
            let model = self.model();
            let rows = model.rows(&s.data, true);
            Ok(cbfd_core::qp::safe_window(
                &rows,
                model.system.u_box.as_ref(),
            ))
        })
    }

    /// One step of the scenario's stepper (RK4 over `dt`, `u` and `w` held).
    fn step<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        guarded(|| {
            let sys = &self.model().system;
            let (n, m, l) = (sys.n(), sys.m(), sys.l());
            let s = states(py, x, "x", n)?;
            let (us, ws) = (states(py, u, "u", m)?, states(py, w, "w", l)?);
            for (name, v) in [("u", &us), ("w", &ws)] {
                if v.count != s.count || v.batched != s.batched {
                    return Err(value_error(format!(
                        "argument `{name}`: expected one per state ({}), got {}",
                        s.count, v.count
                    )));
                }
            }
            let mut out = s.data.clone();
            let dt = self.model().dt;
            let one = |(x, (u, w)): (&mut [f64], (&[f64], &[f64]))| sys.rk4_step(x, u, w, dt);
            if s.count == 1 {
                one((&mut out[..], (&us.data[..], &ws.data[..])));
            } else {
                py.detach(|| {
                    // Without disturbance channels `w` has no numbers to chunk: each
                    // state gets the empty slice.
                    let no_w: &[f64] = &[];
                    if l == 0 {
                        out.par_chunks_mut(n)
                            .zip(us.data.par_chunks(m))
                            .for_each(|(x, u)| one((x, (u, no_w))))
                    } else {
                        out.par_chunks_mut(n)
                            .zip(us.data.par_chunks(m).zip(ws.data.par_chunks(l)))
                            .for_each(one)
                    }
                });
            }
            Ok(per_state(py, out, &s, n))
        })
    }

    fn __repr__(&self) -> String {
        let (n, m, k) = self.dims();
        format!(
            "Scenario({:?}: {n} states, {m} inputs, {k} barriers)",
            self.model().name
        )
    }
}

/// A trained network (a weights file of `cbfd dagger`), bound to its scenario.
#[pyclass(frozen, module = "cbfd")]
struct Network {
    mlp: Arc<Mlp>,
    n: usize,
    m: usize,
}

#[pymethods]
impl Network {
    /// Loads a weights file; refuses one trained for another scenario.
    #[staticmethod]
    fn load(path: PathBuf, scenario: &Scenario) -> PyResult<Network> {
        guarded(|| {
            let mlp = cbfd_daemon::policies::load_weights(&path, scenario.model())
                .map_err(|e| value_error(format!("{e:#}")))?;
            let (n, m, _) = scenario.dims();
            Ok(Network { mlp, n, m })
        })
    }

    /// A network trained in PyTorch: an nn.Sequential's state_dict saved with
    /// safetensors (`cbfd import-torch` from Python), on the scenario's feature map,
    /// with `activation` (default: the scenario's) and the given normalization.
    #[staticmethod]
    #[pyo3(signature = (path, scenario, activation=None, input_mean=None, input_std=None, output_mean=None, output_std=None))]
    fn from_torch(
        path: PathBuf,
        scenario: &Scenario,
        activation: Option<&str>,
        input_mean: Option<Vec<f32>>,
        input_std: Option<Vec<f32>>,
        output_mean: Option<Vec<f32>>,
        output_std: Option<Vec<f32>>,
    ) -> PyResult<Network> {
        guarded(|| {
            use cbfd_core::torch::{from_state_dict, TorchImport};
            let named = |e: &dyn std::fmt::Display| value_error(format!("{}: {e}", path.display()));
            let mut import = TorchImport::for_scenario(&scenario.inner).map_err(|e| named(&e))?;
            if let Some(a) = activation {
                import.activation = cbfd_core::nn::Activation::parse(a)
                    .map_err(|e| value_error(format!("activation: {e}")))?;
            }
            import.input_mean = input_mean;
            import.input_std = input_std;
            import.output_mean = output_mean;
            import.output_std = output_std;
            let bytes = std::fs::read(&path).map_err(|e| named(&e))?;
            let mlp = from_state_dict(&bytes, scenario.model(), &import).map_err(|e| named(&e))?;
            let (n, m, _) = scenario.dims();
            Ok(Network {
                mlp: Arc::new(mlp),
                n,
                m,
            })
        })
    }

    /// The deployed `f32` kernel's control, saturated to `U`: `(m,)` or `(N, m)`.
    fn __call__<'py>(&self, py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        guarded(|| {
            let s = states(py, x, "x", self.n)?;
            let mlp = &self.mlp;
            let out = map_states(py, &s, self.n, self.m, |x, o| mlp.forward(x, o));
            Ok(per_state(py, out, &s, self.m))
        })
    }

    /// The DAgger iteration the network comes from.
    #[getter]
    fn iteration(&self) -> usize {
        self.mlp.iteration
    }
}

/// One episode on the scenario's stepper (the one `cbfd simulate` and the plant use),
/// for the Gymnasium environment: each `advance` steps it and reports what the
/// environment's `info` carries.
#[pyclass(module = "cbfd")]
struct Episode {
    stepper: Stepper<'static>,
    model: Arc<Model>,
    expert: ExpertPolicy,
}

#[pymethods]
impl Episode {
    #[new]
    fn new(
        py: Python<'_>,
        scenario: &Scenario,
        x0: &Bound<'_, PyAny>,
        disturbance: &str,
        seed: u64,
        horizon: usize,
    ) -> PyResult<Episode> {
        guarded(|| {
            let model = scenario.model().clone();
            let s = states(py, x0, "x0", model.system.n())?;
            if s.batched {
                return Err(value_error("argument `x0`: one state"));
            }
            let spec = disturbance_spec(disturbance)?;
            let d = Disturbance::new(&spec, &model.system, seed)
                .map_err(|e| argument_error("disturbance", e))?;
            let expert =
                ExpertPolicy::new(model.clone(), PolicyKind::Exact).map_err(value_error)?;
            Ok(Episode {
                stepper: Stepper::shared(model.clone(), horizon, d, &s.data),
                model,
                expert,
            })
        })
    }

    /// The state now.
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        Array1::from_vec(self.stepper.state().to_vec())
            .into_pyarray(py)
            .into_any()
    }

    /// Applies `u` for one step: `(x, w, end, h, expert_u, qp_status, goal_distance,
    /// inside)`, with `end` `"goal"`, `"collision"`, `"horizon"` or `None`, and `h`, the
    /// expert's control and its status, the distance from the goal's centre over the
    /// goal's states (0 without a goal), and whether some `h < 0`, at the new state.
    #[allow(clippy::type_complexity)]
    fn advance<'py>(
        &mut self,
        py: Python<'py>,
        u: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Option<&'static str>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        &'static str,
        f64,
        bool,
    )> {
        guarded(|| {
            let sys = &self.model.system;
            let (m, l, k) = (sys.m(), sys.l(), self.model.barriers.len());
            let u = states(py, u, "action", m)?;
            if u.batched {
                return Err(value_error("argument `action`: one control"));
            }
            let (w, end) = self.stepper.advance(&u.data, None);
            let x = self.stepper.state().to_vec();
            let mut h = vec![0.0; k];
            self.model.for_each_row(&x, |i, row| h[i] = row.h);
            let mut u_ref = [0.0; MAX_INPUTS];
            self.model.reference.control(&x, &mut u_ref);
            let mut expert = [0.0; MAX_INPUTS];
            let (status, _) = self.expert.solve(&x, &u_ref[..m], &mut expert[..m]);
            let end = end.map(|e| match e {
                cbfd_core::simulate::EpisodeEnd::Goal => "goal",
                cbfd_core::simulate::EpisodeEnd::Collision => "collision",
                cbfd_core::simulate::EpisodeEnd::Horizon => "horizon",
            });
            let distance = self.model.goal.as_ref().map_or(0.0, |g| {
                g.states
                    .iter()
                    .zip(&g.center)
                    .map(|(s, c)| (x[*s] - c).powi(2))
                    .sum::<f64>()
                    .sqrt()
            });
            let inside = h.iter().any(|v| *v < 0.0);
            let arr = |v: Vec<f64>| Array1::from_vec(v).into_pyarray(py).into_any();
            Ok((
                arr(x),
                arr(w[..l].to_vec()),
                end,
                arr(h),
                arr(expert[..m].to_vec()),
                status.as_str(),
                distance,
                inside,
            ))
        })
    }
}

fn policy_kind(policy: &str) -> PyResult<PolicyKind> {
    PolicyKind::from_str(policy).map_err(|e| argument_error("policy", e))
}

fn disturbance_spec(d: &str) -> PyResult<DisturbanceSpec> {
    DisturbanceSpec::from_str(d).map_err(|e| argument_error("disturbance", e))
}

/// `cbfd simulate --json` for one policy and disturbance, as JSON text.
#[pyfunction]
#[pyo3(signature = (scenario, policy="exact", network=None, disturbance="random", episodes=100, seed=1))]
fn simulate_json(
    py: Python<'_>,
    scenario: &Scenario,
    policy: &str,
    network: Option<&Network>,
    disturbance: &str,
    episodes: usize,
    seed: u64,
) -> PyResult<String> {
    guarded(|| {
        let kind = policy_kind(policy)?;
        let spec = disturbance_spec(disturbance)?;
        if episodes == 0 {
            return Err(value_error("argument `episodes`: must be >= 1"));
        }
        let weights = network.map(|n| n.mlp.clone());
        let sc = &scenario.inner;
        let summary = py
            .detach(|| {
                cbfd_core::matrix::run_cell(sc, kind, weights.as_ref(), &spec, episodes, seed)
            })
            .map_err(|e| value_error(format!("{e:#}")))?;
        serde_json::to_string(&summary).map_err(value_error)
    })
}

/// `cbfd evaluate --json`: every policy under every disturbance, as JSON text.
#[pyfunction]
#[pyo3(signature = (scenario, policies, disturbances, network=None, episodes=100, seed=1))]
fn evaluate_json(
    py: Python<'_>,
    scenario: &Scenario,
    policies: Vec<String>,
    disturbances: Vec<String>,
    network: Option<&Network>,
    episodes: usize,
    seed: u64,
) -> PyResult<String> {
    guarded(|| {
        let kinds = policies
            .iter()
            .map(|p| policy_kind(p))
            .collect::<PyResult<Vec<_>>>()?;
        let specs = disturbances
            .iter()
            .map(|d| disturbance_spec(d))
            .collect::<PyResult<Vec<_>>>()?;
        if episodes == 0 {
            return Err(value_error("argument `episodes`: must be >= 1"));
        }
        let weights = network.map(|n| n.mlp.clone());
        let sc = &scenario.inner;
        // Between cells, the GIL is taken back for a moment to see a Ctrl-C.
        let mut interrupt = None;
        let cells = py.detach(|| {
            cbfd_core::matrix::Matrix {
                scenario: sc,
                weights: weights.as_ref(),
                policies: &kinds,
                disturbances: &specs,
                episodes,
                seed,
            }
            .summaries(|_, _| {
                Python::attach(|py| py.check_signals()).map_err(|e| {
                    interrupt = Some(e);
                    cbfd_core::Error::argument("evaluate", "interrupted")
                })
            })
        });
        if let Some(e) = interrupt {
            return Err(e);
        }
        let cells = cells.map_err(|e| value_error(format!("{e:#}")))?;
        serde_json::to_string(&cells).map_err(value_error)
    })
}

/// `cbfd certify --json` (the report, without the files), as JSON text.
#[pyfunction]
#[pyo3(signature = (scenario, network, max_boxes=20_000, seed=1, hold=None))]
fn certify_json(
    py: Python<'_>,
    scenario: &Scenario,
    network: &Network,
    max_boxes: usize,
    seed: u64,
    hold: Option<f64>,
) -> PyResult<String> {
    guarded(|| {
        use cbfd_core::certify::{certify, scenario_region, CertifySettings};
        let sc = &scenario.inner;
        let settings = CertifySettings {
            max_boxes,
            seed,
            hold,
            ..Default::default()
        };
        let mlp = network.mlp.clone();
        let report = py
            .detach(|| certify(&sc.model, &mlp, &scenario_region(sc), &settings))
            .map_err(value_error)?;
        serde_json::to_string(&report).map_err(value_error)
    })
}

/// A client of a running `cbfd controller` or `cbfd up`, over the daemon's own
/// iceoryx2 services and wire (the code `examples/ask_controller.rs` uses).
#[pyclass(unsendable, module = "cbfd")]
struct Client {
    /// The node the ports belong to: kept alive as long as they are.
    _node: cbfd_daemon::services::IpcNode,
    ports: cbfd_daemon::services::ControllerPorts,
    client_id: u64,
    seq: u64,
}

#[pymethods]
impl Client {
    /// Opens the controller's services of `instance`, in the shared-memory domain
    /// `prefix` (default: cbfd's own domain, `cbfd_`, or `CBFD_IOX_PREFIX`'s, as the CLI).
    #[new]
    #[pyo3(signature = (instance, client_id=None, prefix=None))]
    fn new(instance: &str, client_id: Option<u64>, prefix: Option<&str>) -> PyResult<Client> {
        guarded(|| {
            use cbfd_daemon::services::{ControllerPorts, Instance};
            let inst = match prefix {
                Some(p) => Instance::with_prefix(instance, Some(p)),
                None => Instance::new(instance),
            }
            .map_err(|e| value_error(format!("argument `instance`: {e:#}")))?;
            let node = inst
                .node("python-client")
                .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))?;
            let ports = ControllerPorts::open(&inst, &node)
                .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))?;
            // A default id from the process and the time: replies carry it back.
            let client_id = client_id.unwrap_or_else(|| {
                (std::process::id() as u64) << 32 | (cbfd_daemon::wire::now_ns() & 0xffff_ffff)
            });
            Ok(Client {
                _node: node,
                ports,
                client_id,
                seq: 0,
            })
        })
    }

    /// Asks the controller for the control at `x`: `(u, info)`, with `info` holding
    /// `status`, `filtered`, `compute_ns` and `round_trip_ns`. Raises `TimeoutError`
    /// when no controller answers within `timeout` seconds, `ValueError` when it
    /// refuses the state.
    #[pyo3(signature = (x, timeout=1.0))]
    fn control<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        timeout: f64,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, pyo3::types::PyDict>)> {
        guarded(|| {
            use cbfd_daemon::services;
            use cbfd_daemon::wire::{now_ns, ReplyError, StateMsg};
            if !(timeout.is_finite() && timeout > 0.0) {
                return Err(value_error(
                    "argument `timeout`: must be finite and > 0 seconds",
                ));
            }
            let array: PyReadonlyArrayDyn<'_, f64> = match x.extract() {
                Ok(a) => a,
                Err(_) => py
                    .import("numpy")?
                    .call_method1("asarray", (x, "float64"))?
                    .extract()
                    .map_err(|e| value_error(format!("argument `x`: {e}")))?,
            };
            if array.ndim() != 1 || array.len() == 0 || array.len() > MAX_STATES {
                return Err(value_error(format!(
                    "argument `x`: expected one state of 1 to {MAX_STATES} numbers, got shape {:?}",
                    array.shape()
                )));
            }
            let state: Vec<f64> = array.as_array().iter().copied().collect();
            if let Some(i) = state.iter().position(|v| !v.is_finite()) {
                return Err(value_error(format!(
                    "argument `x`: entry [{i}] is {} (states must be finite)",
                    state[i]
                )));
            }
            let give_up = now_ns() + (timeout * 1e9) as u64;
            // Until the controller has seen this client's publisher it may miss the
            // first requests: ask again, each with a fresh sequence number.
            loop {
                self.seq += 1;
                let request = StateMsg::new(self.client_id, self.seq, 0, &state);
                let sent = request.stamp_ns;
                services::send(&self.ports.state, request)
                    .map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))?;
                self.ports
                    .state_event
                    .notify()
                    .map_err(|e| PyRuntimeError::new_err(format!("{e:?}")))?;
                let deadline = (now_ns() + 50_000_000).min(give_up);
                if let Some(reply) =
                    self.ports
                        .await_reply(self.client_id, self.seq, deadline, false)
                {
                    let error = ReplyError::from_code(reply.error);
                    if error != ReplyError::None {
                        return Err(value_error(format!(
                            "the controller refused the state: {error:?}"
                        )));
                    }
                    let m = reply.m as usize;
                    let info = pyo3::types::PyDict::new(py);
                    let status = cbfd_daemon::wire::status_from_code(reply.status);
                    info.set_item("status", status.as_str())?;
                    info.set_item("filtered", reply.filtered != 0)?;
                    info.set_item("compute_ns", reply.compute_ns)?;
                    info.set_item("round_trip_ns", now_ns().saturating_sub(sent))?;
                    let u = Array1::from_vec(reply.u[..m].to_vec())
                        .into_pyarray(py)
                        .into_any();
                    return Ok((u, info));
                }
                if now_ns() >= give_up {
                    return Err(PyTimeoutError::new_err(format!(
                        "no controller answered within {timeout} s"
                    )));
                }
            }
        })
    }

    #[getter]
    fn client_id(&self) -> u64 {
        self.client_id
    }
}

/// The scenario files shipped in `config/`, built into the module: `(name, text)`.
const SHIPPED: &[(&str, &str)] = &[
    ("acc", include_str!("../../config/acc.toml")),
    (
        "double_integrator",
        include_str!("../../config/double_integrator.toml"),
    ),
    ("robot_team", include_str!("../../config/robot_team.toml")),
    (
        "unicycle_accel",
        include_str!("../../config/unicycle_accel.toml"),
    ),
    (
        "water_vehicle",
        include_str!("../../config/water_vehicle.toml"),
    ),
    (
        "water_vehicle_expr",
        include_str!("../../config/water_vehicle_expr.toml"),
    ),
    (
        "water_vehicle_switching",
        include_str!("../../config/water_vehicle_switching.toml"),
    ),
    (
        "water_vehicle_turn_limited",
        include_str!("../../config/water_vehicle_turn_limited.toml"),
    ),
];

/// The shipped scenarios as `(name, TOML text)`, for `cbfd.gym`'s registry.
#[pyfunction]
fn shipped_scenarios() -> Vec<(&'static str, &'static str)> {
    SHIPPED.to_vec()
}

/// Panics inside the guard, for the test that no panic crosses into Python.
#[pyfunction]
fn _panic_for_test(message: &str) -> PyResult<()> {
    guarded(|| panic!("{message}"))
}

#[pymodule]
fn _cbfd(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("ScenarioError", m.py().get_type::<ScenarioError>())?;
    m.add_class::<Scenario>()?;
    m.add_class::<Solution>()?;
    m.add_class::<Network>()?;
    m.add_class::<Episode>()?;
    m.add_class::<Client>()?;
    m.add_function(wrap_pyfunction!(simulate_json, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_json, m)?)?;
    m.add_function(wrap_pyfunction!(certify_json, m)?)?;
    m.add_function(wrap_pyfunction!(shipped_scenarios, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_test, m)?)?;
    Ok(())
}
