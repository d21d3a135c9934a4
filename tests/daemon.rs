//! The daemon as real processes over real iceoryx2 services.

mod common;

use cbfd_core::policy::PolicyKind;
use cbfd_daemon::services::{self, topic, ControllerPorts};
use cbfd_daemon::wire::*;
use common::*;
use serde_json::Value;
use std::time::{Duration, Instant};

fn up_args<'a>(d: &'a Domain, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "up",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &d.instance,
    ];
    v.extend_from_slice(extra);
    v
}

#[test]
fn lockstep_episode_through_two_processes_equals_simulate() {
    let d = Domain::new("lock");
    let dir = d.temp_dir();
    let plant_trace = dir.join("plant.csv");
    let sim_trace = dir.join("sim.csv");
    let pt = format!("--plant-arg={}", plant_trace.display());
    let args = up_args(
        &d,
        &[
            "--policy",
            "exact",
            "--clock",
            "lockstep",
            "--strict",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--disturbance",
            "random",
            "--json",
            "--plant-arg=--trace",
            &pt,
        ],
    );
    let (code, out, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["deadline_misses"], 0, "{err}");
    let (code, _, err) = Proc::spawn(d.command(&[
        "simulate",
        "--config",
        "config/water_vehicle.toml",
        "--policy",
        "exact",
        "--disturbance",
        "random",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--trace",
        sim_trace.to_str().unwrap(),
    ]))
    .finish(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{err}");
    common::assert_same_trace(&plant_trace, &sim_trace);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn episodes_over_three_plants_sum_to_the_simulate_summary() {
    // Plant k flies the episodes whose index is k mod 3, each seeded from its index,
    // asking controller k mod 2: the merged counts are `cbfd simulate`'s, field for field.
    let d = Domain::new("plants3");
    let args = up_args(
        &d,
        &[
            "--policy",
            "exact",
            "--clock",
            "lockstep",
            "--strict",
            "--episodes",
            "7",
            "--seed",
            "5",
            "--disturbance",
            "random",
            "--plants",
            "3",
            "--controllers",
            "2",
            "--json",
        ],
    );
    let (code, out, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let up: Value = serde_json::from_str(&out).unwrap();
    let (code, out, err) = Proc::spawn(d.command(&[
        "simulate",
        "--config",
        "config/water_vehicle.toml",
        "--policy",
        "exact",
        "--disturbance",
        "random",
        "--episodes",
        "7",
        "--seed",
        "5",
        "--json",
    ]))
    .finish(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{err}");
    let sim: Value = serde_json::from_str(&out).unwrap();
    for field in [
        "episodes",
        "reached",
        "collisions",
        "timeouts",
        "min_h",
        "infeasible_steps",
        "relaxed_steps",
        "steps",
        "mean_time_to_goal",
    ] {
        assert_eq!(up[field], sim[field], "{field}");
    }
    assert_eq!(
        (up["plants"].clone(), up["controllers"].clone()),
        (3.into(), 2.into())
    );
    assert_eq!(up["deadline_misses"], 0);
    assert_eq!(up["round_trip_us"]["n"], sim["steps"]);
    assert!(up["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn killed_controller_is_restarted_and_the_plant_keeps_stepping() {
    kill_a_controller_mid_run("kill", 1, 1, 60, "controller started");
}

#[test]
fn of_two_controllers_the_killed_one_is_restarted_and_both_plants_finish() {
    // Enough episodes that the second plant is still flying when its controller dies,
    // also when this test is starved by the ones running beside it.
    kill_a_controller_mid_run("kill2", 2, 2, 2000, "controller 1 started");
}

/// `up --plants P --controllers C` flying `episodes` lockstep episodes; the controller
/// whose start line reads `started_line` is killed while the plants step. It is
/// restarted, its plant counts the gap as misses and control resumes, and every
/// episode is flown.
fn kill_a_controller_mid_run(
    tag: &str,
    plants: usize,
    controllers: usize,
    episodes: usize,
    started_line: &str,
) {
    let d = Domain::new(tag);
    // Lockstep runs ~1000 steps per episode as fast as the round trip allows: enough
    // episodes that the kill lands mid-run.
    let (p, c, e) = (
        plants.to_string(),
        controllers.to_string(),
        episodes.to_string(),
    );
    let args = up_args(
        &d,
        &[
            "--policy",
            "exact",
            "--clock",
            "lockstep",
            "--episodes",
            &e,
            "--seed",
            "3",
            "--plants",
            &p,
            "--controllers",
            &c,
            "--json",
        ],
    );
    let mut up = Proc::spawn(d.command(&args));
    let line = up
        .wait_for_line(started_line, Duration::from_secs(20))
        .expect("controller start line");
    let controller = pid_in(&line);
    up.wait_for_line("plant started", Duration::from_secs(20))
        .expect("plant start");
    // The kill lands while the killed controller's plant (plant j of controller j)
    // steps.
    assert!(
        d.wait_for_steps_of(controllers - 1, 10, Duration::from_secs(60)),
        "the plant never stepped"
    );
    // SAFETY: kill(2) on a controller of the supervisor this test started.
    unsafe { libc::kill(controller, libc::SIGKILL) };
    let restarted = up
        .wait_for_line("restarting", Duration::from_secs(10))
        .expect("a restart");
    assert!(restarted.contains("#1"));
    let (code, out, err) = up.finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).expect(&err);
    assert_eq!(v["controller_restarts"], 1, "{v}");
    let misses = v["deadline_misses"].as_u64().unwrap();
    assert!(misses >= 1, "the gap was not noticed: {v}");
    // Control resumed: the misses are the gap, not the rest of the run.
    assert!(misses < 200, "{v}");
    assert_eq!(v["episodes"], episodes);
    assert_eq!(v["collisions"], 0, "{v}");
    assert!(!alive(controller));
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_nothing() {
    let d = Domain::new("sigint");
    let mut up = Proc::spawn(d.command(&up_args(&d, &["--policy", "exact"])));
    let c = pid_in(
        &up.wait_for_line("controller started", Duration::from_secs(20))
            .unwrap(),
    );
    let p = pid_in(
        &up.wait_for_line("plant started", Duration::from_secs(20))
            .unwrap(),
    );
    // Running: the plant serves its commands (the instance has its files).
    assert!(
        d.wait_for_plant(Duration::from_secs(60)),
        "the plant never served"
    );
    assert!(
        !d.leftovers().is_empty(),
        "a running instance should have files"
    );
    // How fast it stops is measured by `benches/soak.sh`, not asserted here; the
    // bound only keeps a hang from stalling the suite.
    up.signal(libc::SIGINT);
    let (code, _, err) = up.finish(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{err}");
    assert!(!alive(c) && !alive(p));
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// The files of iceoryx2's default domain (`iox2_`), which every application that
/// keeps iceoryx2's default configuration shares.
fn default_domain_files() -> Vec<String> {
    let prefix = iceoryx2::config::Config::default()
        .global
        .prefix
        .to_string();
    let mut files = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        for entry in walkdir(std::path::Path::new(dir)) {
            let name = entry.file_name().unwrap().to_string_lossy().to_string();
            if name.starts_with(&prefix) {
                files.push(entry.display().to_string());
            }
        }
    }
    files.sort();
    files
}

fn walkdir(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walkdir(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn cbfd_never_touches_another_applications_iceoryx2_domain() {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    // Another application: a node and a service of its own in iceoryx2's default
    // domain, publishing while cbfd runs.
    let counter = iceoryx2::config::Config::default()
        .global
        .node
        .global_mgmt_suffix
        .to_string();
    let had_domain = default_domain_files().iter().any(|f| f.ends_with(&counter));
    let name = format!("other-app-{}", std::process::id());
    let node = NodeBuilder::new()
        .name(&NodeName::new(&name).unwrap())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let service = node
        .service_builder(&ServiceName::new(&format!("{name}/data")).unwrap())
        .publish_subscribe::<u64>()
        .open_or_create()
        .unwrap();
    let publisher = service.publisher_builder().create().unwrap();
    let subscriber = service.subscriber_builder().create().unwrap();
    let before = default_domain_files();
    assert!(!before.is_empty(), "the other application keeps no files");

    // `cbfd up` in cbfd's own default domain: no CBFD_IOX_PREFIX. (No `Domain`: its
    // cleanup would remove the files of every cbfd run on this machine.)
    let instance = format!("otherapp{}", std::process::id());
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_cbfd"));
    cmd.args([
        "up",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &instance,
        "--policy",
        "exact",
        "--clock",
        "lockstep",
        "--episodes",
        "3",
        "--json",
    ])
    .env_remove("CBFD_IOX_PREFIX")
    .current_dir(root())
    .stdin(std::process::Stdio::null());
    let mut up = Proc::spawn(cmd);
    // While it runs, the default domain holds the other application's node only.
    let mut cbfd_nodes_seen = Vec::new();
    while up.running() {
        let _ = Node::<ipc::Service>::list(&Config::default(), |state| {
            let node_name = match &state {
                NodeState::Alive(v) => v.details().as_ref().map(|d| d.name().to_string()),
                NodeState::Dead(v) => v.details().as_ref().map(|d| d.name().to_string()),
                _ => None,
            };
            if let Some(n) = node_name.filter(|n| n.starts_with("cbfd-")) {
                cbfd_nodes_seen.push(n);
            }
            CallbackProgression::Continue
        });
        publisher.send_copy(7).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    let (code, out, err) = up.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 3, "{out}");
    assert!(
        cbfd_nodes_seen.is_empty(),
        "cbfd joined the default domain: {cbfd_nodes_seen:?}"
    );
    // The other application's segments are all there, none added, and it still talks.
    assert_eq!(default_domain_files(), before);
    publisher.send_copy(42).unwrap();
    let mut last = None;
    while let Some(sample) = subscriber.receive().unwrap() {
        last = Some(*sample);
    }
    assert_eq!(last, Some(42));
    drop((publisher, subscriber, service, node));
    if !had_domain {
        // SAFETY: this test made the default domain, and its one node has ended.
        let _ = unsafe {
            iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&Config::default())
        };
    }
}

#[test]
fn two_instances_side_by_side_do_not_see_each_other() {
    // Same iceoryx2 domain, two instance names, different policies and seeds.
    let d = Domain::new("pair");
    let other = format!("{}b", d.instance);
    let run = |instance: &str, policy: &str, seed: &str| {
        Proc::spawn(d.command(&[
            "up",
            "--config",
            "config/water_vehicle.toml",
            "--instance",
            instance,
            "--policy",
            policy,
            "--clock",
            "lockstep",
            "--strict",
            "--episodes",
            "2",
            "--seed",
            seed,
            "--json",
        ]))
    };
    let a = run(&d.instance, "exact", "21");
    let b = run(&other, "nominal-qp", "22");
    let (ca, oa, ea) = a.finish(Duration::from_secs(180));
    let (cb, ob, eb) = b.finish(Duration::from_secs(180));
    assert_eq!(ca, Some(0), "{ea}");
    assert_eq!(cb, Some(0), "{eb}");
    let va: Value = serde_json::from_str(&oa).unwrap();
    let vb: Value = serde_json::from_str(&ob).unwrap();
    for (v, policy, seed) in [(&va, "exact", "21"), (&vb, "nominal-qp", "22")] {
        assert_eq!(v["deadline_misses"], 0, "{v}");
        assert_eq!(v["refused_steps"], 0, "{v}");
        // Each equals the in-process run of its own policy and seed: no cross-talk.
        let (code, out, err) = Proc::spawn(d.command(&[
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            policy,
            "--disturbance",
            "random",
            "--episodes",
            "2",
            "--seed",
            seed,
            "--json",
        ]))
        .finish(Duration::from_secs(60));
        assert_eq!(code, Some(0), "{err}");
        let s: Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["steps"], s["steps"], "{policy}");
        assert_eq!(v["min_h"], s["min_h"], "{policy}");
    }
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn bad_requests_get_error_replies_and_the_controller_keeps_serving() {
    let d = Domain::new("bad");
    let ctl = start_controller(&d);
    let inst = d.instance();
    let node = inst.node("test-client").unwrap();
    let ports = ControllerPorts::open(&inst, &node).unwrap();
    let client = 77;
    let mut seq = 10;
    let ask = |x: &[f64], episode: u64, seq: u64| -> ControlMsg {
        let mut m = StateMsg::new(client, seq, episode, x);
        if x.len() == 99 {
            m.n = 9; // a dimension no scenario here has
        }
        services::send(&ports.state, m).unwrap();
        ports.state_event.notify().unwrap();
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            while let Ok(Some(r)) = ports.control.receive() {
                if r.client == client && r.seq == seq {
                    return *r;
                }
            }
            let _ = ports
                .control_event
                .timed_wait(|_| {}, Duration::from_millis(10));
        }
        panic!("no reply to seq {seq}");
    };
    let good = [8.5, 8.0, 0.3];
    let cases: Vec<(Vec<f64>, u64, ReplyError)> = vec![
        (vec![8.5, f64::NAN, 0.3], 0, ReplyError::NotFinite),
        (vec![8.5, f64::INFINITY, 0.3], 0, ReplyError::NotFinite),
        (vec![8.5, 8.0], 0, ReplyError::BadDimension),
        (vec![0.0; 99], 0, ReplyError::BadDimension),
        (vec![8.5, 1e9, 0.3], 0, ReplyError::OutOfRange),
        (good.to_vec(), 12345, ReplyError::UnknownEpisode),
    ];
    for (x, ep, want) in cases {
        seq += 1;
        let r = ask(&x, ep, seq);
        assert_eq!(ReplyError::from_code(r.error), want, "{x:?}");
    }
    seq += 1;
    let r = ask(&good, 0, seq);
    assert_eq!(r.error, 0);
    assert!(r.u[0].is_finite());
    // The last sequence number again (a resend after a lost reply) gets the same
    // answer; an older one is refused.
    let again = ask(&good, 0, seq);
    assert_eq!((again.error, again.u[0]), (0, r.u[0]));
    let r = ask(&good, 0, seq - 1);
    assert_eq!(ReplyError::from_code(r.error), ReplyError::StaleSequence);
    // And it still serves.
    let r = ask(&good, 0, seq + 1);
    assert_eq!(r.error, 0);
    // The expert's answer equals the in-process expert's.
    let sc = cbfd_core::Scenario::from_file(std::path::Path::new(&config("water_vehicle.toml")))
        .unwrap();
    let mut p = cbfd_core::policy::ExpertPolicy::new(sc.model, PolicyKind::Exact).unwrap();
    let mut u = [0.0];
    cbfd_core::policy::Policy::control(&mut p, &good, &mut u);
    assert_eq!(r.u[0], u[0]);
    drop(ports);
    drop(node);
    stop_controller(ctl, &d);
}

#[test]
fn a_controller_policy_swap_takes_effect_and_a_bad_one_is_refused() {
    let d = Domain::new("swap");
    let ctl = start_controller(&d);
    let inst = d.instance();
    let node = inst.node("test-swap").unwrap();
    let cmd: services::Pub<ControllerCommand> =
        services::publisher(&inst, &node, topic::CONTROLLER_COMMAND).unwrap();
    let status: services::Sub<ControllerStatus> =
        services::subscriber(&inst, &node, topic::CONTROLLER_STATUS).unwrap();
    let ports = ControllerPorts::open(&inst, &node).unwrap();
    let await_status = |seq: u64| -> ControllerStatus {
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            // The controller wakes on the state event; poke it.
            let _ = ports.state_event.notify();
            if let Ok(Some(s)) = status.receive() {
                if s.command_seq == seq {
                    return *s;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("no status for command {seq}");
    };
    services::send(
        &cmd,
        ControllerCommand::set_policy(1, PolicyKind::NominalQp, 1.0, None),
    )
    .unwrap();
    let s = await_status(1);
    assert_eq!(s.ok, 1);
    assert_eq!(s.policy, policy_code(PolicyKind::NominalQp));
    // NN without weights: refused, the previous policy stays.
    services::send(
        &cmd,
        ControllerCommand::set_policy(2, PolicyKind::Nn, 1.0, None),
    )
    .unwrap();
    let s = await_status(2);
    assert_eq!(s.ok, 0);
    assert_eq!(s.policy, policy_code(PolicyKind::NominalQp));
    drop((cmd, status, ports));
    drop(node);
    stop_controller(ctl, &d);
}

#[test]
fn a_plant_refuses_nan_and_malformed_controls_from_a_rogue_controller() {
    // The test is the controller: it answers the real plant process with NaN,
    // infinite, wrong-dimension and valid controls in turn.
    let d = Domain::new("rogue");
    let inst = d.instance();
    let node = inst.node("rogue-controller").unwrap();
    let states: services::Sub<StateMsg> = services::subscriber(&inst, &node, topic::STATE).unwrap();
    let controls: services::Pub<ControlMsg> =
        services::publisher(&inst, &node, topic::CONTROL).unwrap();
    let notify = services::notifier(&inst, &node, topic::CONTROL_EVENT).unwrap();
    let telemetry: services::Sub<TelemetryMsg> =
        services::subscriber(&inst, &node, topic::TELEMETRY).unwrap();
    let (mut telemetry_steps, mut labelled) = (0u64, 0u64);
    let dir = d.temp_dir();
    let trace = dir.join("trace.csv");
    let plant = Proc::spawn(d.command(&[
        "plant",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &d.instance,
        "--clock",
        "lockstep",
        "--episodes",
        "1",
        "--disturbance",
        "none",
        "--timeout-ms",
        "200",
        "--trace",
        trace.to_str().unwrap(),
    ]));
    let (mut answered, mut k) = (0u64, 0u64);
    let end = Instant::now() + Duration::from_secs(60);
    while Instant::now() < end && alive(plant.pid()) {
        while let Ok(Some(s)) = states.receive() {
            k += 1;
            let (u, m) = match k % 4 {
                0 => (f64::NAN, 1),
                1 => (f64::INFINITY, 1),
                2 => (0.5, 7),
                _ => (0.5, 1),
            };
            let mut r = ControlMsg {
                client: s.client,
                seq: s.seq,
                episode: s.episode,
                state_stamp_ns: s.stamp_ns,
                stamp_ns: 0,
                compute_ns: 0,
                error: 0,
                policy: policy_code(PolicyKind::Exact),
                status: 0,
                intervened: 0,
                filtered: 0,
                _pad: 0,
                // A NaN label must not reach DAgger either.
                has_expert: 1,
                m,
                u: [0.0; cbfd_core::limits::MAX_INPUTS],
                expert_u: [f64::NAN; cbfd_core::limits::MAX_INPUTS],
            };
            r.u[0] = u;
            services::send(&controls, r).unwrap();
            let _ = notify.notify();
            answered += 1;
        }
        while let Ok(Some(t)) = telemetry.receive() {
            telemetry_steps += 1;
            labelled += t.has_expert as u64;
        }
        std::thread::sleep(Duration::from_micros(50));
    }
    while let Ok(Some(t)) = telemetry.receive() {
        telemetry_steps += 1;
        labelled += t.has_expert as u64;
    }
    let (code, out, err) = plant.finish(Duration::from_secs(10));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    let steps = v["steps"].as_u64().unwrap();
    let refused = v["refused_steps"].as_u64().unwrap();
    assert!(answered >= steps, "{answered} answers, {steps} steps");
    // Three of every four answers are malformed and each is refused, not applied.
    assert!(
        refused * 4 >= steps * 3 - 4,
        "{refused} refused of {steps}: {out}"
    );
    // Every label was NaN: none reached the telemetry DAgger learns from.
    assert_eq!(telemetry_steps, steps);
    assert_eq!(labelled, 0, "a NaN label was passed on");
    let text = std::fs::read_to_string(&trace).unwrap();
    for line in text.lines().skip(1) {
        assert!(
            !line.contains("NaN") && !line.contains("inf"),
            "a bad control reached the dynamics: {line}"
        );
    }
    drop((states, controls, notify, telemetry));
    drop(node);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
    let _ = std::fs::remove_dir_all(dir);
}

/// An example program of `examples/`, built by `cargo test` next to the tests.
fn example(name: &str) -> std::path::PathBuf {
    let deps = std::env::current_exe().unwrap();
    let dir = deps.parent().unwrap().parent().unwrap().join("examples");
    let exe = dir.join(name);
    assert!(exe.exists(), "{} not built", exe.display());
    exe
}

fn example_command(d: &Domain, name: &str, args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(example(name));
    c.args(args)
        .env("CBFD_IOX_PREFIX", &d.prefix)
        .current_dir(root())
        .stdin(std::process::Stdio::null());
    c
}

#[test]
fn the_examples_serve_a_real_plant_and_ask_a_real_controller() {
    // examples/minimal_controller.rs answers a real plant for a whole strict episode.
    let d = Domain::new("exa");
    let cfg = config("water_vehicle.toml");
    let mut ctl = Proc::spawn(example_command(
        &d,
        "minimal_controller",
        &[&cfg, &d.instance],
    ));
    ctl.wait_for_line("serving", Duration::from_secs(20))
        .expect("the example controller serves");
    let (code, out, err) = Proc::spawn(d.command(&[
        "plant",
        "--config",
        &cfg,
        "--instance",
        &d.instance,
        "--clock",
        "lockstep",
        "--strict",
        "--episodes",
        "1",
        "--seed",
        "4",
    ]))
    .finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        (v["deadline_misses"].as_u64(), v["reached"].as_u64()),
        (Some(0), Some(1)),
        "{v}"
    );
    ctl.signal(libc::SIGTERM);
    let (code, _, err) = ctl.finish(Duration::from_secs(20));
    assert_eq!(code, Some(0), "{err}");

    // examples/ask_controller.rs gets the real controller's answer: the expert's.
    let ctl = start_controller(&d);
    let (code, out, err) = Proc::spawn(example_command(
        &d,
        "ask_controller",
        &[&d.instance, "8.5,8,0.3"],
    ))
    .finish(Duration::from_secs(30));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let sc = cbfd_core::Scenario::from_file(std::path::Path::new(&cfg)).unwrap();
    let mut expert = cbfd_core::policy::ExpertPolicy::new(sc.model, PolicyKind::Exact).unwrap();
    let mut u = [0.0];
    cbfd_core::policy::Policy::control(&mut expert, &[8.5, 8.0, 0.3], &mut u);
    assert_eq!(v["u"][0].as_f64(), Some(u[0]));
    stop_controller(ctl, &d);
}

/// Every scenario written in the file (no Rust) through the commands other tools call:
/// `eval`, `simulate`, `evaluate`, `bench` (with its round trips through controller
/// processes) and `up` (plant and controller processes, strict lockstep), each with the
/// right number of inputs and no collision for the robust expert.
#[test]
fn every_scenario_written_in_the_file_runs_through_every_command() {
    let d = Domain::new("written");
    let dir = d.temp_dir();
    let run = |args: &[&str]| -> Value {
        let (code, out, err) = Proc::spawn(d.command(args)).finish(Duration::from_secs(180));
        assert_eq!(code, Some(0), "{args:?}: {err}");
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("{args:?}: {e}: {out}"))
    };
    for (name, state, m) in [
        ("unicycle_accel", "8.5,8,0.3,1", 2),
        ("acc", "20,100", 1),
        ("robot_team", "1,5,0,0,5,1,0,0", 4),
    ] {
        let config = format!("config/{name}.toml");
        let v = run(&["eval", "--config", &config, "--state", state, "--json"]);
        assert_eq!(v["u_qp"].as_array().unwrap().len(), m, "{name}: {v}");
        assert_eq!(v["status"], "solved", "{name}: {v}");
        let v = run(&[
            "simulate",
            "--config",
            &config,
            "--policy",
            "exact",
            "--disturbance",
            "worst",
            "--episodes",
            "2",
            "--json",
        ]);
        assert_eq!(v["collisions"], 0, "{name}: {v}");
        assert!(v["steps"].as_u64().unwrap() > 100, "{name}: {v}");
        let out_dir = dir.join(name);
        let cells = run(&[
            "evaluate",
            "--config",
            &config,
            "--policy",
            "exact",
            "--policy",
            "nominal-qp",
            "--disturbance",
            "worst",
            "--episodes",
            "2",
            "--out",
            out_dir.to_str().unwrap(),
            "--json",
        ]);
        assert_eq!(cells.as_array().unwrap().len(), 2, "{name}: {cells}");
        assert!(out_dir.join("evaluate.png").exists());
        let v = run(&[
            "bench",
            "--config",
            &config,
            "--policies",
            "exact,qp",
            "--samples",
            "300",
            "--json",
        ]);
        assert!(v["compute_ns"]["exact"]["p50"].as_u64().unwrap() > 0, "{v}");
        assert!(
            v["round_trip_ns"].as_object().unwrap().len() >= 2,
            "{name}: {v}"
        );
        let v = run(&[
            "up",
            "--config",
            &config,
            "--instance",
            &d.instance,
            "--policy",
            "exact",
            "--clock",
            "lockstep",
            "--strict",
            "--disturbance",
            "worst",
            "--episodes",
            "1",
            "--json",
        ]);
        assert_eq!(v["collisions"], 0, "{name}: {v}");
        assert_eq!(v["deadline_misses"], 0, "{name}: {v}");
        assert!(v["steps"].as_u64().unwrap() > 100, "{name}: {v}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}
