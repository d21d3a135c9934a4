//! The processes cbfd starts: typed specs of each, rendered into this binary's command
//! line in one place ([`ChildSpec::args`]) and started by one helper
//! ([`ChildSpec::spawn`]). `up` starts controller, plant and recorder from them, the
//! DAgger client starts `up`, the bench starts controllers. A test in the CLI parses
//! every rendering back and gets the spec again.

use crate::plant::Clock;
use crate::rt::RtOptions;
use anyhow::Context;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::policy::PolicyKind;
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What every process of an instance is told.
#[derive(Clone, Debug, PartialEq)]
pub struct CommonSpec {
    pub config: PathBuf,
    pub instance: String,
}

/// `cbfd controller`.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerSpec {
    /// Which controller of `up --controllers M` (0 for the only one).
    pub index: usize,
    pub policy: PolicyKind,
    pub weights: Option<PathBuf>,
    /// The network's certificate, for `certified`.
    pub certificate: Option<PathBuf>,
    pub spin: bool,
    pub realtime: RtOptions,
}

/// What a plant runs (the options `up` forwards to its plant).
#[derive(Clone, Debug, PartialEq)]
pub struct PlantRunSpec {
    pub clock: Clock,
    pub episodes: Option<usize>,
    pub seed: u64,
    pub disturbance: DisturbanceSpec,
    pub rate_hz: Option<f64>,
    pub strict: bool,
}

impl PlantRunSpec {
    /// Refuses a run no plant can fly on `model` ([`crate::plant::check_run`]).
    pub fn check(&self, model: &cbfd_core::Model) -> Result<(), crate::plant::OptionError> {
        crate::plant::check_run(
            self.clock,
            self.episodes,
            &self.disturbance,
            self.rate_hz,
            self.strict,
            model,
        )
    }
}

/// `cbfd plant`.
#[derive(Clone, Debug, PartialEq)]
pub struct PlantSpec {
    /// Which plant of `up --plants N` (0 for the only one).
    pub index: usize,
    /// N: with `--episodes`, this plant flies the episodes whose index is `index` mod N.
    pub count: usize,
    /// The controller of `up --controllers M` it asks.
    pub controller: usize,
    pub run: PlantRunSpec,
    pub spin: bool,
    pub realtime: RtOptions,
    /// Further plant options, passed through as given (`up --plant-arg`).
    pub extra: Vec<String>,
}

/// `cbfd record` writing a file.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordSpec {
    pub target: RecordTarget,
    pub every: u64,
    pub no_footer: bool,
}

/// Where a recorder's stream goes.
#[derive(Clone, Debug, PartialEq)]
pub enum RecordTarget {
    /// An `.rrd` file.
    File(PathBuf),
    /// A Rerun gRPC server, `rerun+http://HOST:PORT/proxy` (a viewer, or `rerun
    /// --serve-grpc` / `--serve-web` on another machine).
    Connect(String),
}

/// `cbfd up`.
#[derive(Clone, Debug, PartialEq)]
pub struct UpSpec {
    /// Plant processes (`--plants`), served by `controllers` controllers.
    pub plants: usize,
    pub controllers: usize,
    pub controller: ControllerSpec,
    pub run: PlantRunSpec,
    pub spin: bool,
    pub record: Option<RecordSpec>,
    pub json: bool,
}

/// Refuses process counts `up` cannot honour, naming the flag: at least one plant,
/// between 1 and `plants` controllers, and one plant for a recorder (it follows one
/// plant's telemetry).
pub fn check_counts(plants: usize, controllers: usize, recording: bool) -> anyhow::Result<()> {
    if plants == 0 || (plants > 1 && recording) {
        anyhow::bail!(
            "argument `--plants`: at least 1, and 1 with a recorder (it follows one plant), got {plants}"
        );
    }
    if controllers == 0 || controllers > plants {
        anyhow::bail!(
            "argument `--controllers`: between 1 and --plants ({plants}), got {controllers}"
        );
    }
    Ok(())
}

/// A process of this binary, by its spec.
#[derive(Clone, Debug, PartialEq)]
pub enum ChildSpec {
    Controller(CommonSpec, ControllerSpec),
    Plant(CommonSpec, PlantSpec),
    Record(CommonSpec, RecordSpec),
    Up(CommonSpec, UpSpec),
    /// The raw transport's responder ([`crate::echo`]); `true`: spinning.
    Echo(CommonSpec, bool),
}

fn push(v: &mut Vec<OsString>, flag: &str, value: impl Into<OsString>) {
    v.push(flag.into());
    v.push(value.into());
}

impl CommonSpec {
    fn render(&self, v: &mut Vec<OsString>) {
        push(v, "--config", self.config.as_os_str());
        push(v, "--instance", &self.instance);
    }
}

impl RtOptions {
    fn render(&self, v: &mut Vec<OsString>) {
        if let Some(cpu) = self.cpu {
            push(v, "--cpu", cpu.to_string());
        }
        if let Some(p) = self.fifo_priority {
            push(v, "--fifo", p.to_string());
        }
        if self.mlockall {
            v.push("--mlock".into());
        }
    }
}

impl PlantRunSpec {
    fn render(&self, v: &mut Vec<OsString>) {
        push(v, "--clock", self.clock.as_str());
        if let Some(n) = self.episodes {
            push(v, "--episodes", n.to_string());
        }
        push(v, "--seed", self.seed.to_string());
        // The spec's text form parses back to the same spec (knots exactly).
        push(v, "--disturbance", self.disturbance.to_string());
        if let Some(r) = self.rate_hz {
            // `{:?}`: the shortest text that parses back to the same f64.
            push(v, "--rate", format!("{r:?}"));
        }
        if self.strict {
            v.push("--strict".into());
        }
    }
}

impl ControllerSpec {
    fn render_choice(&self, v: &mut Vec<OsString>) {
        push(v, "--policy", self.policy.as_str());
        if let Some(w) = &self.weights {
            push(v, "--weights", w.as_os_str());
        }
        if let Some(c) = &self.certificate {
            push(v, "--certificate", c.as_os_str());
        }
    }
}

impl ChildSpec {
    /// The command line, after the binary's name.
    pub fn args(&self) -> Vec<OsString> {
        let mut v: Vec<OsString> = Vec::new();
        match self {
            ChildSpec::Controller(common, c) => {
                v.push("controller".into());
                common.render(&mut v);
                if c.index > 0 {
                    push(&mut v, "--controller-index", c.index.to_string());
                }
                c.render_choice(&mut v);
                if c.spin {
                    v.push("--spin".into());
                }
                c.realtime.render(&mut v);
            }
            ChildSpec::Plant(common, p) => {
                v.push("plant".into());
                common.render(&mut v);
                if p.index > 0 {
                    push(&mut v, "--plant-index", p.index.to_string());
                }
                if p.count > 1 {
                    push(&mut v, "--plants", p.count.to_string());
                }
                if p.controller > 0 {
                    push(&mut v, "--controller-index", p.controller.to_string());
                }
                p.run.render(&mut v);
                if p.spin {
                    v.push("--spin".into());
                }
                p.realtime.render(&mut v);
                v.extend(p.extra.iter().map(OsString::from));
            }
            ChildSpec::Record(common, r) => {
                v.push("record".into());
                common.render(&mut v);
                match &r.target {
                    RecordTarget::File(out) => push(&mut v, "--out", out.as_os_str()),
                    RecordTarget::Connect(url) => push(&mut v, "--connect", url),
                }
                push(&mut v, "--every", r.every.to_string());
                if r.no_footer {
                    v.push("--no-footer".into());
                }
            }
            ChildSpec::Echo(common, spin) => {
                v.push("echo".into());
                common.render(&mut v);
                if *spin {
                    v.push("--spin".into());
                }
            }
            ChildSpec::Up(common, u) => {
                v.push("up".into());
                common.render(&mut v);
                if u.plants > 1 {
                    push(&mut v, "--plants", u.plants.to_string());
                }
                if u.controllers > 1 {
                    push(&mut v, "--controllers", u.controllers.to_string());
                }
                u.controller.render_choice(&mut v);
                u.run.render(&mut v);
                if u.spin {
                    v.push("--spin".into());
                }
                if u.controller.realtime != RtOptions::default() {
                    v.push("--rt".into());
                }
                if let Some(r) = &u.record {
                    match &r.target {
                        RecordTarget::File(out) => push(&mut v, "--record", out.as_os_str()),
                        RecordTarget::Connect(url) => push(&mut v, "--record-connect", url),
                    }
                    push(&mut v, "--record-every", r.every.to_string());
                    if r.no_footer {
                        v.push("--record-no-footer".into());
                    }
                }
                if u.json {
                    v.push("--json".into());
                }
            }
        }
        v
    }

    /// What the process is called in logs.
    pub fn role(&self) -> &'static str {
        match self {
            ChildSpec::Controller(..) => "controller",
            ChildSpec::Plant(..) => "plant",
            ChildSpec::Record(..) => "record",
            ChildSpec::Up(..) => "up",
            ChildSpec::Echo(..) => "echo",
        }
    }

    /// Starts the process (this same binary), stdin closed, stderr inherited unless
    /// `quiet`; its stdout as asked.
    pub fn spawn(&self, stdout: Stdio, quiet: bool) -> anyhow::Result<Child> {
        let exe = std::env::current_exe().context("locating the cbfd binary")?;
        Command::new(exe)
            .args(self.args())
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(if quiet {
                Stdio::null()
            } else {
                Stdio::inherit()
            })
            .spawn()
            .with_context(|| format!("starting `cbfd {}`", self.role()))
    }
}

/// The realtime options `up --rt` gives both of its children.
pub fn up_realtime() -> RtOptions {
    RtOptions {
        cpu: None,
        fifo_priority: Some(50),
        mlockall: true,
    }
}

/// SIGTERM, then SIGKILL after `grace`, to each child not yet reaped. A reaped
/// child's pid may already belong to another process: it is never signalled
/// (`try_wait` returns the status it keeps once a child is reaped; an exited but
/// unreaped child still holds its pid). Every child is reaped when it returns.
pub fn terminate(children: &mut [&mut Child], grace: Duration) {
    for c in children.iter_mut() {
        if matches!(c.try_wait(), Ok(None)) {
            // SAFETY: kill(2) on the id of a child we started and have not reaped.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
    }
    let start = Instant::now();
    loop {
        let mut alive = false;
        for c in children.iter_mut() {
            if matches!(c.try_wait(), Ok(None)) {
                alive = true;
            }
        }
        if !alive {
            return;
        }
        if start.elapsed() >= grace {
            for c in children.iter_mut() {
                if matches!(c.try_wait(), Ok(None)) {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
