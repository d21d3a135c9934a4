//! `cbfd up`: cleans what dead nodes left, starts the controller and the plant as
//! child processes (re-executing this binary), reaps them, restarts a controller
//! that dies, forwards Ctrl-C/SIGTERM, and leaves nothing of its instance behind.

use crate::children::{terminate, ChildSpec, CommonSpec, ControllerSpec, PlantSpec, RecordSpec};
use crate::services::{ControllerPorts, Instance};
use crate::signals;
use crate::wire::*;
use std::io::Read;
use std::process::{Child, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The supervisor's client id for its readiness probe.
const PROBE_CLIENT: u64 = 2;

pub struct UpOptions {
    pub instance: Instance,
    /// The config and instance every child is told.
    pub common: CommonSpec,
    /// The first controller; `controllers` of them are started, controller `j` with
    /// index `j`.
    pub controller: ControllerSpec,
    pub controllers: usize,
    /// The first plant; `plants` of them are started, plant `k` with index `k`,
    /// asking controller `k mod controllers`.
    pub plant: PlantSpec,
    pub plants: usize,
    /// A recorder, started before the plant (so it sees the first step), stopped last.
    pub recorder: Option<RecordSpec>,
    /// How long the controller may take to answer its first probe.
    pub ready_timeout: Duration,
}

/// What `up` observed.
pub struct UpReport {
    /// What each plant printed (with `--episodes`: its [`crate::plant::PlantReport`]).
    pub plant_outputs: Vec<String>,
    /// The first plant to end badly, else the last to end.
    pub plant_status: Option<ExitStatus>,
    pub controller_restarts: u32,
    pub stale_nodes_cleaned: usize,
}

/// Asks controller `index` for a control until it answers: then it is serving.
fn wait_ready(
    inst: &Instance,
    index: usize,
    scenario_n: usize,
    timeout: Duration,
    child: &mut Child,
) -> anyhow::Result<()> {
    let node = inst.node("supervisor")?;
    let ports = ControllerPorts::open_for(inst, &node, index)?;
    let start = Instant::now();
    let mut seq = 0;
    let x = vec![0.0; scenario_n];
    while start.elapsed() < timeout {
        if signals::stop_requested() {
            return Ok(());
        }
        if let Some(st) = child.try_wait()? {
            anyhow::bail!("the controller exited before serving ({st})");
        }
        seq += 1;
        crate::services::send(&ports.state, StateMsg::new(PROBE_CLIENT, seq, 0, &x))?;
        let _ = ports.state_event.notify();
        if ports
            .await_reply(PROBE_CLIENT, seq, now_ns() + 50_000_000, false)
            .is_some()
        {
            return Ok(());
        }
    }
    anyhow::bail!("the controller did not answer within {timeout:?}")
}

/// Restarts every controller that has exited: its dead node's resources removed, a
/// new process started (backing off when they keep dying at once).
fn restart_dead(
    inst: &Instance,
    controllers: &mut [Child],
    specs: &[ChildSpec],
    restarts: &mut u32,
    last_restart: &mut Instant,
) -> anyhow::Result<()> {
    for (j, controller) in controllers.iter_mut().enumerate() {
        if let Some(st) = controller.try_wait()? {
            // Its node died without cleaning up: clean, then start a new one.
            inst.remove_stale_resources();
            *restarts += 1;
            eprintln!(
                "[up] {} exited ({st}); restarting (#{restarts})",
                controller_name(j)
            );
            // Back off when it keeps dying at once (bad weights, bad config).
            let since = last_restart.elapsed();
            if since < Duration::from_millis(500) {
                std::thread::sleep(Duration::from_millis(500) - since);
            }
            *last_restart = Instant::now();
            *controller = specs[j].spawn(Stdio::inherit(), false)?;
            eprintln!(
                "[up] {} started (pid {})",
                controller_name(j),
                controller.id()
            );
        }
    }
    Ok(())
}

/// Controller `j` in the log (the only one is "controller").
fn controller_name(j: usize) -> String {
    if j == 0 {
        "controller".into()
    } else {
        format!("controller {j}")
    }
}

/// The controllers' and the plants' specs: plant `i` asks controller `i mod count`.
fn child_specs(opts: &UpOptions, controllers_n: usize) -> (Vec<ChildSpec>, Vec<ChildSpec>) {
    let controller_specs: Vec<ChildSpec> = (0..controllers_n)
        .map(|index| {
            ChildSpec::Controller(
                opts.common.clone(),
                ControllerSpec {
                    index,
                    ..opts.controller.clone()
                },
            )
        })
        .collect();
    let plant_specs: Vec<ChildSpec> = (0..opts.plants.max(1))
        .map(|index| {
            ChildSpec::Plant(
                opts.common.clone(),
                PlantSpec {
                    index,
                    controller: index % controllers_n,
                    ..opts.plant.clone()
                },
            )
        })
        .collect();
    (controller_specs, plant_specs)
}

/// Starts the observers (the recorder) and waits, up to the ready timeout, until each
/// has subscribed to the telemetry.
fn start_observers(opts: &UpOptions) -> anyhow::Result<Vec<Child>> {
    let inst = &opts.instance;
    let mut extras: Vec<Child> = Vec::new();
    if let Some(r) = &opts.recorder {
        let c = ChildSpec::Record(opts.common.clone(), r.clone()).spawn(Stdio::inherit(), false)?;
        eprintln!("[up] record started (pid {})", c.id());
        extras.push(c);
    }
    if !extras.is_empty() {
        let node = inst.node("supervisor")?;
        let t0 = Instant::now();
        while crate::services::subscriber_count::<TelemetryMsg>(
            inst,
            &node,
            crate::services::topic::TELEMETRY,
        )? < extras.len()
        {
            if t0.elapsed() > opts.ready_timeout
                || extras
                    .iter_mut()
                    .any(|c| matches!(c.try_wait(), Ok(Some(_))))
            {
                eprintln!("[up] an observer did not subscribe; going on without waiting");
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(extras)
}

/// Each plant's stdout, read to its end on a thread of its own (its report).
fn read_stdout(plants: &mut [Child]) -> Vec<std::thread::JoinHandle<String>> {
    plants
        .iter_mut()
        .map(|p| {
            let mut out = p.stdout.take();
            std::thread::spawn(move || {
                let mut s = String::new();
                if let Some(out) = out.as_mut() {
                    let _ = out.read_to_string(&mut s);
                }
                s
            })
        })
        .collect()
}

/// Runs the supervisor until the plant finishes (finite runs) or a signal arrives.
pub fn run(opts: UpOptions, state_dim: usize) -> anyhow::Result<UpReport> {
    signals::install();
    let inst = &opts.instance;
    let stale = inst.remove_stale_resources();
    if stale > 0 {
        eprintln!("[up] removed the resources of {stale} dead iceoryx2 node(s)");
    }
    let controllers_n = opts.controllers.max(1);
    let (controller_specs, plant_specs) = child_specs(&opts, controllers_n);
    let mut controllers: Vec<Child> = Vec::with_capacity(controllers_n);
    for (j, spec) in controller_specs.iter().enumerate() {
        let started = spec.spawn(Stdio::inherit(), false).and_then(|mut c| {
            eprintln!("[up] {} started (pid {})", controller_name(j), c.id());
            let ready = wait_ready(inst, j, state_dim, opts.ready_timeout, &mut c);
            controllers.push(c);
            ready
        });
        if let Err(e) = started {
            terminate(
                &mut controllers.iter_mut().collect::<Vec<_>>(),
                Duration::from_millis(500),
            );
            inst.remove_stale_resources();
            return Err(e);
        }
    }
    // Observers (the recorder) first, so they see the first step.
    let mut extras = start_observers(&opts)?;
    let mut plants: Vec<Child> = Vec::with_capacity(plant_specs.len());
    for spec in &plant_specs {
        match spec.spawn(Stdio::piped(), false) {
            Ok(c) => {
                eprintln!("[up] {} started (pid {})", spec.role(), c.id());
                plants.push(c);
            }
            Err(e) => {
                // Nothing of this run outlives it: what started is stopped.
                let mut started: Vec<&mut Child> = plants.iter_mut().collect();
                started.extend(controllers.iter_mut());
                started.extend(extras.iter_mut());
                terminate(&mut started, Duration::from_millis(800));
                inst.remove_stale_resources();
                return Err(e);
            }
        }
    }
    let readers = read_stdout(&mut plants);
    // A finite run (`--episodes`) ends when every plant has flown its share, or one
    // fails; a serving one when any plant ends.
    let finite = opts.plant.run.episodes.is_some();
    let mut ended: Vec<Option<ExitStatus>> = vec![None; plants.len()];
    let mut restarts = 0u32;
    let mut plant_status = None;
    let mut last_restart = Instant::now() - Duration::from_secs(10);
    let mut failure = None;
    loop {
        if signals::stop_requested() {
            break;
        }
        for (p, e) in plants.iter_mut().zip(ended.iter_mut()) {
            if e.is_none() {
                *e = p.try_wait().ok().flatten();
            }
        }
        let failed = ended.iter().flatten().find(|st| !st.success()).copied();
        if failed.is_some() || (!finite && ended.iter().any(Option::is_some)) {
            plant_status = failed.or_else(|| ended.iter().flatten().next().copied());
            break;
        }
        if ended.iter().all(Option::is_some) {
            plant_status = ended.iter().flatten().last().copied();
            break;
        }
        if let Err(e) = restart_dead(
            inst,
            &mut controllers,
            &controller_specs,
            &mut restarts,
            &mut last_restart,
        ) {
            // Stopped like any other run below, then reported.
            failure = Some(e);
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut children: Vec<&mut Child> = plants.iter_mut().collect();
    children.extend(controllers.iter_mut());
    terminate(&mut children, Duration::from_millis(800));
    // Observers last: they drain what the plant sent before they flush.
    terminate(
        &mut extras.iter_mut().collect::<Vec<_>>(),
        Duration::from_millis(900),
    );
    if plant_status.is_none() {
        plant_status = plants[0].try_wait().ok().flatten();
    }
    let plant_outputs = readers
        .into_iter()
        .map(|r| r.join().unwrap_or_default())
        .collect();
    let cleaned = inst.remove_stale_resources();
    if cleaned > 0 {
        eprintln!("[up] removed the resources of {cleaned} node(s) that did not exit cleanly");
    }
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(UpReport {
        plant_outputs,
        plant_status,
        controller_restarts: restarts,
        stale_nodes_cleaned: stale,
    })
}
