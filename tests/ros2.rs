//! `cbfd ros2`: the nodes as real processes over real DDS, each test in a DDS domain
//! of its own; peers written with ros2-client here, and with Eclipse Cyclone DDS
//! (an implementation cbfd did not write) in the ignored test `.ci/run` runs.

mod common;

use cbfd_ros2::dds::{self, RosNode};
use cbfd_ros2::msgs::{DiagnosticArray, DiagnosticStatus, Float64MultiArray, Twist, TwistStamped};
use cbfd_ros2::settings::Ros2Settings;
use common::{config, root, Proc};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A DDS domain no other test of this run uses (the pid spreads concurrent runs).
fn domain(k: u16) -> u16 {
    100 + (std::process::id() % 20) as u16 * 6 + k
}

fn cbfd(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cbfd"));
    c.args(args).current_dir(root()).stdin(Stdio::null());
    c
}

fn controller(domain: u16, config_file: &str, policy: &str) -> Proc {
    controller_at(domain, &config(config_file), policy)
}

fn controller_at(domain: u16, config_path: &str, policy: &str) -> Proc {
    let d = domain.to_string();
    let mut p = Proc::spawn(cbfd(&[
        "ros2",
        "controller",
        "--config",
        config_path,
        "--domain",
        &d,
        "--policy",
        policy,
    ]));
    assert!(
        p.wait_for_line("[ros2 controller] domain", Duration::from_secs(30))
            .is_some(),
        "the controller did not start"
    );
    p
}

/// Stops a node by SIGINT (its Ctrl-C) and checks it exits cleanly.
fn stop(p: Proc) -> String {
    p.signal(libc::SIGINT);
    let (code, _, err) = p.finish(Duration::from_secs(10));
    assert_eq!(code, Some(0), "{err}");
    err
}

/// A peer node: writes states, reads what the controller sends back.
struct Peer {
    _node: RosNode,
    state: dds::Writer<Float64MultiArray>,
    control: dds::Subscription<Float64MultiArray>,
    twist: dds::Subscription<Twist>,
    diagnostics: dds::Subscription<DiagnosticArray>,
}

/// What came back for one state.
#[derive(Debug, Default)]
struct Answer {
    control: Option<Vec<f64>>,
    twist: Option<Twist>,
    diagnostic: Option<DiagnosticStatus>,
}

impl Peer {
    fn new(domain: u16) -> Peer {
        let s = Ros2Settings::default();
        let mut node = RosNode::new(domain, &s.namespace, "test_peer").unwrap();
        Peer {
            state: node.writer("state", dds::stream_qos(&s)).unwrap(),
            control: node.subscribe("control", dds::stream_qos(&s)).unwrap(),
            twist: node.subscribe("cmd_vel", dds::stream_qos(&s)).unwrap(),
            diagnostics: node
                .subscribe("diagnostics", dds::diagnostics_qos())
                .unwrap(),
            _node: node,
        }
    }

    /// Writes `x` until its diagnostic comes back (discovery takes a moment), then
    /// gathers the control and Twist that carry its stamp.
    fn ask(&self, x: &[f64], twist: bool) -> Answer {
        let end = Instant::now() + Duration::from_secs(20);
        while Instant::now() < end {
            let stamp = self
                .state
                .write_now(Float64MultiArray::vector("x".into(), x.to_vec()))
                .unwrap();
            let mut a = Answer::default();
            let wait = Instant::now() + Duration::from_millis(300);
            while Instant::now() < wait {
                while let Ok(Some((c, info))) = self.control.take() {
                    if c.stamp() == Some(stamp) {
                        // The reply's DDS source timestamp is the state's too.
                        assert_eq!(dds::received_stamp(&info), Some(stamp));
                        a.control = Some(c.data);
                    }
                }
                while let Ok(Some((t, info))) = self.twist.take() {
                    if dds::received_stamp(&info) == Some(stamp) {
                        a.twist = Some(t);
                    }
                }
                while let Ok(Some((d, _))) = self.diagnostics.take() {
                    if d.header.stamp == stamp.time() {
                        a.diagnostic = d.status.into_iter().next();
                    }
                }
                let complete = a.diagnostic.is_some()
                    && (a.diagnostic.as_ref().unwrap().level == DiagnosticStatus::ERROR
                        || (a.control.is_some() && (a.twist.is_some() || !twist)));
                if complete {
                    // Anything else for this stamp would come right after: wait for it.
                    std::thread::sleep(Duration::from_millis(30));
                    while let Ok(Some((c, _))) = self.control.take() {
                        if c.stamp() == Some(stamp) {
                            a.control = Some(c.data);
                        }
                    }
                    return a;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        panic!("no answer to {x:?} within 20 s");
    }
}

fn eval_u_qp(config_file: &str, x: &[f64]) -> Vec<f64> {
    let state: Vec<String> = x.iter().map(|v| format!("{v:?}")).collect();
    let out = cbfd(&[
        "eval",
        "--config",
        &config(config_file),
        "--state",
        &state.join(","),
        "--json",
    ])
    .output()
    .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v["u_qp"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u.as_f64().unwrap())
        .collect()
}

#[test]
fn a_ros2_client_peer_gets_the_controls_of_cbfd_eval() {
    let d = domain(0);
    for file in ["water_vehicle.toml", "unicycle_accel.toml"] {
        let sc = cbfd_core::Scenario::from_file(&root().join("config").join(file)).unwrap();
        let ctl = controller(d, file, "qp");
        let peer = Peer::new(d);
        for x in sc.model.sample_initial_states(12, 7) {
            let a = peer.ask(&x, true);
            let diag = a.diagnostic.expect("a diagnostic");
            assert_eq!(diag.level, DiagnosticStatus::OK, "{diag:?}");
            assert_eq!(diag.value("qp_status"), Some("solved"));
            let h_min: f64 = diag.value("h_min").unwrap().parse().unwrap();
            let expected_h = sc
                .model
                .barriers
                .iter()
                .map(|b| b.h(&x))
                .fold(f64::INFINITY, f64::min);
            assert_eq!(h_min, expected_h);
            assert!(diag.value("compute_ns").unwrap().parse::<u64>().unwrap() > 0);
            let u = a.control.expect("a control");
            // The same policy code as `cbfd eval`'s QP: the same bits.
            assert_eq!(u, eval_u_qp(file, &x), "{file} at {x:?}");
            let t = a.twist.expect("a Twist");
            let speed = if file == "water_vehicle.toml" {
                1.0
            } else {
                x[3]
            };
            assert_eq!(t.linear.x, speed);
            assert_eq!(t.angular.z, u[0]);
            assert_eq!((t.linear.y, t.angular.x), (0.0, 0.0));
        }
        stop(ctl);
    }
}

#[test]
fn a_stamped_twist_carries_the_state_s_stamp_in_its_header() {
    let d = domain(5);
    let dir = std::env::temp_dir().join(format!("cbfd-ros2-stamped-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("water_vehicle_stamped.toml");
    let text = std::fs::read_to_string(config("water_vehicle.toml")).unwrap();
    assert!(text.contains("\ndepth = 1\n"));
    std::fs::write(
        &file,
        text.replace("\ndepth = 1\n", "\ndepth = 1\nstamped_twist = true\n"),
    )
    .unwrap();
    let ctl = controller_at(d, file.to_str().unwrap(), "qp");
    let s = Ros2Settings::default();
    let mut node = RosNode::new(d, &s.namespace, "stamped_peer").unwrap();
    let state = node
        .writer::<Float64MultiArray>("state", dds::stream_qos(&s))
        .unwrap();
    let twist = node
        .subscribe::<TwistStamped>("cmd_vel", dds::stream_qos(&s))
        .unwrap();
    let x = [8.5, 8.0, 0.3];
    let u = eval_u_qp("water_vehicle.toml", &x);
    let end = Instant::now() + Duration::from_secs(20);
    let mut got = None;
    while got.is_none() && Instant::now() < end {
        let stamp = state
            .write_now(Float64MultiArray::vector("x".into(), x.to_vec()))
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
        while let Ok(Some((t, _))) = twist.take() {
            if t.header.stamp == stamp.time() {
                got = Some(t);
            }
        }
    }
    stop(ctl);
    let t = got.expect("a TwistStamped with the state's stamp");
    assert_eq!((t.twist.linear.x, t.twist.angular.z), (1.0, u[0]));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_states_get_an_error_diagnostic_and_no_control_and_the_node_keeps_serving() {
    let d = domain(1);
    let ctl = controller(d, "water_vehicle.toml", "exact");
    let peer = Peer::new(d);
    let good = [8.5, 8.0, 0.3];
    assert!(peer.ask(&good, true).control.is_some());
    let cases: [(&[f64], &str, &str); 5] = [
        (
            &[1.0, 2.0],
            "bad_dimension",
            "it has 2 entries, the scenario has 3",
        ),
        (&[1.0, 2.0, 3.0, 4.0], "bad_dimension", "it has 4 entries"),
        (&[f64::NAN, 1.0, 1.0], "not_finite", "entry 0 is NaN"),
        (
            &[1.0, 1.0, f64::NEG_INFINITY],
            "not_finite",
            "entry 2 is -inf",
        ),
        (
            &[1.0, 1e7, 1.0],
            "out_of_range",
            "entry 1 (10000000) exceeds",
        ),
    ];
    for (x, code, words) in cases {
        let a = peer.ask(x, false);
        let diag = a.diagnostic.unwrap();
        assert_eq!(diag.level, DiagnosticStatus::ERROR, "{x:?}");
        assert_eq!(diag.value("error"), Some(code), "{x:?}");
        assert!(diag.message.contains(words), "{x:?}: {}", diag.message);
        assert!(a.control.is_none(), "{x:?} got a control");
        assert!(a.twist.is_none(), "{x:?} got a Twist");
        // Still serving.
        let after = peer.ask(&good, true);
        assert_eq!(after.diagnostic.unwrap().level, DiagnosticStatus::OK);
        assert!(after.control.is_some());
    }
    let err = stop(ctl);
    assert!(err.contains("[ros2 controller] stopped"), "{err}");
}

#[test]
fn plant_and_controller_nodes_in_lockstep_fly_the_episodes_of_cbfd_simulate() {
    let d = domain(2).to_string();
    let dir = std::env::temp_dir().join(format!("cbfd-ros2-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (plant_trace, sim_trace) = (dir.join("plant.csv"), dir.join("sim.csv"));
    let file = config("water_vehicle.toml");
    let ctl = controller(d.parse().unwrap(), "water_vehicle.toml", "exact");
    let run = ["--episodes", "2", "--seed", "5", "--disturbance", "random"];
    let mut plant_args = vec![
        "ros2", "plant", "--config", &file, "--domain", &d, "--clock", "lockstep", "--json",
        "--trace",
    ];
    let pt = plant_trace.display().to_string();
    plant_args.push(&pt);
    plant_args.extend(run);
    let (code, out, err) = Proc::spawn(cbfd(&plant_args)).finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    stop(ctl);
    let report: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(report["deadline_misses"], 0);
    let st = sim_trace.display().to_string();
    let mut sim_args = vec![
        "simulate", "--config", &file, "--policy", "exact", "--json", "--trace", &st,
    ];
    sim_args.extend(run);
    let sim = cbfd(&sim_args).output().unwrap();
    assert!(sim.status.success());
    let sim: Value = serde_json::from_slice(&sim.stdout).unwrap();
    // The summary, field for field but the policy's name, and every step bit for bit.
    let mut summary = report["summary"].clone();
    summary["policy"] = sim["policy"].clone();
    assert_eq!(summary, sim);
    common::assert_same_trace(&plant_trace, &sim_trace);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stamp_written_through_dds_comes_back_as_the_readers_source_timestamp() {
    // The plant pairs replies by stamp: the stamp `write_now` returns must be what
    // a reader of that sample sees.
    let d = domain(3);
    let mut a = RosNode::new(d, "/cbfd", "a").unwrap();
    let b = RosNode::new(d, "/cbfd", "b").unwrap();
    let sub = a
        .subscribe::<Float64MultiArray>("probe", dds::diagnostics_qos())
        .unwrap();
    let w = b
        .writer::<Float64MultiArray>("probe", dds::diagnostics_qos())
        .unwrap();
    let mut sent = Vec::new();
    let mut matched = 0;
    let end = Instant::now() + Duration::from_secs(20);
    while matched < 50 && Instant::now() < end {
        let k = sent.len();
        sent.push(
            w.write_now(Float64MultiArray::vector("x".into(), vec![k as f64]))
                .unwrap(),
        );
        std::thread::sleep(Duration::from_millis(2));
        while let Ok(Some((m, info))) = sub.take() {
            let k = m.data[0] as usize;
            assert_eq!(dds::received_stamp(&info), Some(sent[k]), "sample {k}");
            matched += 1;
        }
    }
    assert!(matched >= 50, "{matched} samples arrived");
}

/// Interop with Eclipse Cyclone DDS (`pip install cyclonedds`): its Python peer
/// writes states as a ROS 2 node on rmw_cyclonedds would, and must get back the
/// controls of `cbfd eval`, the stamps it wrote, and an error diagnostic for each
/// bad state. `.ci/run` installs it and runs this with `CBFD_CYCLONE_PYTHON`.
#[test]
#[ignore = "needs the cyclonedds Python package: .ci/run installs it"]
fn a_cyclone_dds_peer_gets_controls_and_diagnostics() {
    let python = std::env::var("CBFD_CYCLONE_PYTHON").unwrap_or_else(|_| "python3".into());
    let d = domain(4);
    let ctl = controller(d, "water_vehicle.toml", "qp");
    let sc = cbfd_core::Scenario::from_file(&root().join("config/water_vehicle.toml")).unwrap();
    let good = sc.model.sample_initial_states(8, 3);
    let mut states: Vec<Value> = good.iter().map(|x| serde_json::json!(x)).collect();
    states.push(serde_json::json!([1.0, 2.0]));
    states.push(serde_json::json!(["nan", 1.0, 1.0]));
    states.push(serde_json::json!([1.0, "inf", 1.0]));
    let out = Command::new(&python)
        .arg(root().join("tests/ros2_cyclone.py"))
        .arg(d.to_string())
        .arg(serde_json::to_string(&states).unwrap())
        .output()
        .expect("run the Cyclone DDS peer");
    let err = stop(ctl);
    assert!(
        out.status.success(),
        "{}\n{}\n{err}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), states.len());
    for (x, r) in good.iter().zip(&lines) {
        assert_eq!(r["level"], 0, "{r}");
        let u: Vec<f64> = r["control"]["data"]
            .as_array()
            .expect("a control")
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(u, eval_u_qp("water_vehicle.toml", x));
        let sent = r["sent_stamp"].as_i64().unwrap();
        for back in [
            &r["control"]["label_stamp"],
            &r["control"]["source_timestamp"],
        ] {
            assert!((back.as_i64().unwrap() - sent).abs() <= 1, "{r}");
        }
    }
    let expected = ["bad_dimension", "not_finite", "not_finite"];
    for (r, code) in lines[good.len()..].iter().zip(expected) {
        assert_eq!(r["level"], 2, "{r}");
        assert_eq!(r["values"]["error"], code, "{r}");
        assert!(r["control"].is_null(), "{r}");
    }
}
