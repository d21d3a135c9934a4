//! `cbfd ros2`: the nodes as real processes over real DDS, each test in a DDS domain
//! of its own; peers written with ros2-client here, and, in the ignored tests
//! `.ci/run` runs, implementations cbfd did not write: Eclipse Cyclone DDS, and
//! rclpy on Fast DDS (ROS 2's own client library on its default middleware).

mod common;

use cbfd_ros2::controller::STATUS_TOPIC;
use cbfd_ros2::dds::{self, RosNode};
use cbfd_ros2::msgs::{DiagnosticArray, DiagnosticStatus, Float64MultiArray, Twist, TwistStamped};
use cbfd_ros2::settings::Ros2Settings;
use common::{config, root, Proc};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A DDS domain no other test of this run uses (the pid spreads concurrent runs).
fn domain(k: u16) -> u16 {
    assert!(k < 13);
    20 + (std::process::id() % 16) as u16 * 13 + k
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
            state: node.writer("state", dds::publish_qos(1)).unwrap(),
            control: node.subscribe("control", dds::stream_qos(&s)).unwrap(),
            twist: node.subscribe("cmd_vel", dds::stream_qos(&s)).unwrap(),
            diagnostics: node
                .subscribe(STATUS_TOPIC, dds::diagnostics_qos())
                .unwrap(),
            _node: node,
        }
    }

    /// Writes `x` until its record comes back (discovery takes a moment), then
    /// gathers the control that carries its stamp, and the Twist that came with it
    /// (a plain Twist has no stamp; the answers to earlier states were taken).
    fn ask(&self, x: &[f64], twist: bool) -> Answer {
        let end = Instant::now() + Duration::from_secs(20);
        while Instant::now() < end {
            let stamp = self.state.write_labelled(x.to_vec()).unwrap();
            let mut a = Answer::default();
            let wait = Instant::now() + Duration::from_millis(300);
            while Instant::now() < wait {
                while let Ok(Some((c, _))) = self.control.take() {
                    if c.stamp() == Some(stamp) {
                        a.control = Some(c.data);
                    }
                }
                while let Ok(Some((t, _))) = self.twist.take() {
                    a.twist = Some(t);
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
        .writer::<Float64MultiArray>("state", dds::publish_qos(1))
        .unwrap();
    let twist = node
        .subscribe::<TwistStamped>("cmd_vel", dds::stream_qos(&s))
        .unwrap();
    let x = [8.5, 8.0, 0.3];
    let u = eval_u_qp("water_vehicle.toml", &x);
    let end = Instant::now() + Duration::from_secs(20);
    let mut got = None;
    while got.is_none() && Instant::now() < end {
        let stamp = state.write_labelled(x.to_vec()).unwrap();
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
        // The control carries the state's source timestamp in its label.
        let sent = r["sent_stamp"].as_i64().unwrap();
        let back = r["control"]["label_stamp"].as_i64().unwrap();
        assert!((back - sent).abs() <= 1, "{r}");
    }
    let expected = ["bad_dimension", "not_finite", "not_finite"];
    for (r, code) in lines[good.len()..].iter().zip(expected) {
        assert_eq!(r["level"], 2, "{r}");
        assert_eq!(r["values"]["error"], code, "{r}");
        assert!(r["control"].is_null(), "{r}");
    }
}

/// The Python of a venv with the ROS 2 wheels (`ros-rclpy`, `ros-rmw-fastrtps-cpp`,
/// the message packages), which `.ci/run` makes.
fn rclpy_python() -> String {
    std::env::var("CBFD_RCLPY_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Runs `tests/ros2_rclpy.py` in DDS domain `d` (on `rmw_fastrtps_cpp`); its JSON
/// lines.
fn rclpy(d: u16, args: &[&str]) -> Vec<Value> {
    let out = Command::new(rclpy_python())
        .arg(root().join("tests/ros2_rclpy.py"))
        .args(args)
        .env("ROS_DOMAIN_ID", d.to_string())
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .stdin(Stdio::null())
        .output()
        .expect("run the rclpy peer");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// `cbfd ros2 filter` on `config_path`, with `ros_args` after `--ros-args`.
fn filter(d: u16, config_path: &str, ros_args: &[&str]) -> Proc {
    let ds = d.to_string();
    let mut args = vec!["ros2", "filter", "--config", config_path, "--domain", &ds];
    if !ros_args.is_empty() {
        args.push("--ros-args");
        args.extend(ros_args);
    }
    let mut p = Proc::spawn(cbfd(&args));
    assert!(
        p.wait_for_line("[ros2 filter] domain", Duration::from_secs(30))
            .is_some(),
        "the filter did not start"
    );
    p
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|u| u.as_f64().unwrap())
        .collect()
}

/// `cbfd eval --u-ref`: the exact QP's control for a nominal control, and its status.
fn eval_u_exact(config_file: &str, x: &[f64], u_ref: &[f64]) -> (Vec<f64>, Value) {
    let list = |v: &[f64]| {
        v.iter()
            .map(|v| format!("{v:?}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    let out = cbfd(&[
        "eval",
        "--config",
        &config(config_file),
        "--state",
        &list(x),
        "--u-ref",
        &list(u_ref),
        "--json",
    ])
    .output()
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    (floats(&v["u_exact"]), v["exact_status"].clone())
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn an_rclpy_robot_and_teleop_get_the_filtered_command_of_cbfd_eval() {
    let d = domain(6);
    for file in ["water_vehicle.toml", "unicycle_accel.toml"] {
        let sc = cbfd_core::Scenario::from_file(&root().join("config").join(file)).unwrap();
        let settings = Ros2Settings::of(&sc).unwrap();
        let twist_map = settings.twist.as_ref().unwrap();
        let node = filter(d, &config(file), &[]);
        // Odometry states (position, yaw, forward speed) and teleop commands.
        let mut cases = Vec::new();
        let mut states = Vec::new();
        // X0, and states 1 m outside each obstacle heading at its centre.
        let mut xs = sc.model.sample_initial_states(6, 11);
        let obstacles = [
            ((4.0, 2.5), 0.7),
            ((5.0, 6.5), 0.5),
            ((7.0, 4.75), 0.4),
            ((2.5, 5.0), 0.3),
            ((7.5, 2.5), 0.5),
        ];
        for (k, ((cx, cy), r_sq)) in obstacles.into_iter().enumerate() {
            let (phi, d) = (0.5 + 1.3 * k as f64, f64::sqrt(r_sq) + 1.0);
            let heading = phi - std::f64::consts::PI + 0.05;
            let mut x = vec![cx + d * phi.cos(), cy + d * phi.sin(), heading];
            if xs[0].len() == 4 {
                x.push(1.0);
            }
            xs.push(x);
        }
        for (k, x) in xs.into_iter().enumerate() {
            let speed = x.get(3).copied().unwrap_or(0.0);
            // Near an obstacle, the teleop asks for straight ahead.
            let turn = if k < 6 { -2.0 + 0.7 * k as f64 } else { 0.0 };
            let nominal = [0.8 + 0.05 * k as f64, turn];
            let u_ref: Vec<f64> = if x.len() == 3 {
                vec![nominal[1]]
            } else {
                vec![nominal[1], 2.0 * (nominal[0] - speed)]
            };
            cases.push(serde_json::json!({
                "state": [x[0], x[1], x[2], speed], "nominal": nominal, "u_ref": u_ref,
            }));
            states.push((x, u_ref));
        }
        let cases_json = serde_json::to_string(&cases).unwrap();
        let answers = rclpy(d, &["filter", &cases_json]);
        stop(node);
        assert_eq!(answers.len(), states.len());
        let mut filtered = 0;
        for ((x, u_ref), a) in states.iter().zip(&answers) {
            let values = &a["values"];
            let (u, status) = eval_u_exact(file, x, u_ref);
            assert_eq!(values["qp_status"], status, "{file} {a}");
            let want = twist_map.eval(x, &u);
            let got = floats(&a["cmd_vel"]);
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (g - w).abs() <= 1e-9,
                    "{file} at {x:?}: cmd_vel {got:?}, eval {u:?}"
                );
            }
            let intervention: f64 = values["intervention"].as_str().unwrap().parse().unwrap();
            let norm = u
                .iter()
                .zip(u_ref)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt();
            assert!((intervention - norm).abs() <= 1e-9, "{a}");
            filtered += usize::from(norm > 1e-9);
        }
        // The cases ask the filter for something: some commands it changes.
        assert!(filtered > 0, "{file}: the filter changed no command");
    }
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn through_the_filter_a_robot_driven_at_an_obstacle_passes_beside_it_and_without_it_collides() {
    let d = domain(7);
    let file = config("water_vehicle.toml");
    let sc = cbfd_core::Scenario::from_file(std::path::Path::new(&file)).unwrap();
    let h_min = |steps: &[Value]| {
        steps
            .iter()
            .map(|s| {
                let x = floats(&s["x"]);
                sc.model
                    .barriers
                    .iter()
                    .map(|b| b.h(&x))
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(f64::INFINITY, f64::min)
    };
    // From (8.5, 8) heading straight at obstacle 3's centre (7, 4.75), at 1 m/s.
    let start = ["8.5", "8.0", "-2.0032", "6"];
    let node = filter(d, &file, &[]);
    let mut args = vec!["drive"];
    args.extend(start);
    let filtered = rclpy(d, &args);
    stop(node);
    args.push("direct");
    let direct = rclpy(d, &args);
    assert!(
        h_min(&direct) < 0.0,
        "the teleop alone must hit the obstacle"
    );
    let h = h_min(&filtered);
    assert!(h > 0.0, "through the filter: min h {h}");
    // Beside the obstacle and past it: below its centre's height, still moving.
    let last = floats(&filtered.last().unwrap()["x"]);
    assert!(last[1] < 4.75, "{last:?}");
    assert!(filtered.iter().all(|s| s["v"] == 1.0));
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn the_filter_stops_the_robot_when_odometry_or_the_nominal_command_stops_and_on_nan() {
    let d = domain(8);
    let node = filter(
        d,
        &config("water_vehicle.toml"),
        &["-p", "state_timeout:=0.2", "-p", "nominal_timeout:=0.3"],
    );
    let r = &rclpy(d, &["timeouts"])[0];
    let period = cbfd_ros2::filter::WATCHDOG.as_secs_f64();
    // The odometry comes every 20 ms: a stale command is noticed at the next state.
    for (what, timeout, step) in [("nominal", 0.3, 0.02), ("state", 0.2, period)] {
        let c = &r[what];
        assert_eq!(c["moving_before"], true, "{r}");
        let after = c["stop_after_s"]
            .as_f64()
            .unwrap_or_else(|| panic!("no stop: {r}"));
        // Scheduling on 2 cores and the DDS hop: 60 ms of slack each way.
        assert!(
            after <= timeout + step + 0.06,
            "{what}: stop after {after} s"
        );
        assert!(
            after >= timeout - 0.06,
            "{what}: stopped early, after {after} s"
        );
        assert_eq!(c["moving_after_stop"], false, "{r}");
        assert_eq!(c["warn"], true, "{what}: no WARN on /diagnostics: {r}");
    }
    let n = &rclpy(d, &["nan"])[0];
    stop(node);
    assert!(n["commands"].as_u64().unwrap() > 0, "{n}");
    assert_eq!(n["all_stop"], true, "{n}");
    let e = &n["errors"][0];
    assert_eq!(e["name"], "/cbfd/cbfd_filter", "{n}");
    assert_eq!(e["values"]["error"], "not_finite", "{n}");
    assert!(e["message"].as_str().unwrap().contains("NaN"), "{n}");
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn ros_args_place_the_filter_and_the_ros_graph_lists_its_topics() {
    let d = domain(9);
    let node = filter(
        d,
        &config("water_vehicle.toml"),
        &[
            "-r",
            "cmd_vel:=/robot/cmd_vel",
            "-p",
            "state_timeout:=0.2",
            "-r",
            "__node:=safety",
        ],
    );
    let g = &rclpy(d, &["graph", "safety", "/cbfd"])[0];
    stop(node);
    let pubs = &g["publishers"];
    assert_eq!(pubs["/robot/cmd_vel"][0], "geometry_msgs/msg/Twist", "{g}");
    assert_eq!(
        pubs["/diagnostics"][0], "diagnostic_msgs/msg/DiagnosticArray",
        "{g}"
    );
    assert_eq!(
        pubs["/cbfd/control"][0], "std_msgs/msg/Float64MultiArray",
        "{g}"
    );
    assert_eq!(
        pubs["/cbfd/control_status"][0], "diagnostic_msgs/msg/DiagnosticArray",
        "{g}"
    );
    assert!(pubs.get("/cbfd/cmd_vel").is_none(), "{g}");
    let subs = &g["subscriptions"];
    assert_eq!(subs["/cbfd/odom"][0], "nav_msgs/msg/Odometry", "{g}");
    assert_eq!(
        subs["/cbfd/cmd_vel_nominal"][0], "geometry_msgs/msg/Twist",
        "{g}"
    );
    // What cbfd does not take is refused, naming it.
    for (bad, says) in [
        (vec!["--params-file", "p.yaml"], "--params-file"),
        (vec!["-p", "colour:=red"], "`colour`"),
        (vec!["-p", "state_timeout:=soon"], "state_timeout:=soon"),
    ] {
        let mut args = vec![
            "ros2",
            "filter",
            "--config",
            "config/water_vehicle.toml",
            "--ros-args",
        ];
        args.extend(bad);
        let out = cbfd(&args).output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{err}");
    }
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn an_rclpy_node_gets_the_controllers_controls_of_cbfd_eval() {
    let d = domain(10);
    let sc = cbfd_core::Scenario::from_file(&root().join("config/water_vehicle.toml")).unwrap();
    let states = sc.model.sample_initial_states(8, 5);
    let ctl = controller(d, "water_vehicle.toml", "qp");
    let answers = rclpy(d, &["controller", &serde_json::to_string(&states).unwrap()]);
    stop(ctl);
    assert_eq!(answers.len(), states.len());
    for (x, a) in states.iter().zip(&answers) {
        assert_eq!(
            floats(&a["control"]),
            eval_u_qp("water_vehicle.toml", x),
            "{a}"
        );
    }
}

#[test]
#[ignore = "needs rclpy on Fast DDS (the ROS 2 wheels): .ci/run installs them"]
fn rclpy_with_default_qos_echoes_every_state_and_control_of_the_real_time_plant() {
    let d = domain(11);
    let dir = std::env::temp_dir().join(format!("cbfd-ros2-echo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let trace = dir.join("plant.csv");
    let mut echo = Command::new(rclpy_python());
    echo.arg(root().join("tests/ros2_rclpy.py"))
        .arg("echo")
        .env("ROS_DOMAIN_ID", d.to_string())
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .stdin(Stdio::null());
    let mut echo = Proc::spawn(echo);
    assert!(echo
        .wait_for_line("ready", Duration::from_secs(30))
        .is_some());
    let ctl = controller(d, "water_vehicle.toml", "exact");
    let (ds, file, tr) = (
        d.to_string(),
        config("water_vehicle.toml"),
        trace.display().to_string(),
    );
    let (code, _, err) = Proc::spawn(cbfd(&[
        "ros2",
        "plant",
        "--config",
        &file,
        "--domain",
        &ds,
        "--clock",
        "realtime",
        "--episodes",
        "1",
        "--seed",
        "5",
        "--disturbance",
        "random",
        "--trace",
        &tr,
    ]))
    .finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    let (_, out, echo_err) = echo.finish(Duration::from_secs(150));
    stop(ctl);
    let seen: Value = serde_json::from_str(out.lines().last().unwrap_or("{}"))
        .unwrap_or_else(|e| panic!("{e}: {out}\n{echo_err}"));
    // The plant's states, from its trace (the `x` columns, in shortest exact form).
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let xs: Vec<usize> = (0..3)
        .map(|k| header.iter().position(|h| *h == format!("x{k}")).unwrap())
        .collect();
    let steps: Vec<Vec<f64>> = lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            xs.iter().map(|&i| f[i].parse().unwrap()).collect()
        })
        .collect();
    let mut states: Vec<Vec<f64>> = serde_json::from_value(seen["states"].clone()).unwrap();
    // A state the plant sent again while it waited for the first reply, once.
    states.dedup();
    // DDS delivers to a reader from the moment it is matched (discovery takes some of
    // the plant's first steps at 100 Hz, more on busy cores); reliable from there on:
    // what rclpy got, with ROS's default QoS, is the plant's steps from one on, every
    // one, in order, bit for bit.
    let first = states
        .first()
        .and_then(|x0| steps.iter().position(|x| x == x0))
        .unwrap_or_else(|| panic!("rclpy got none of {} steps: {seen}", steps.len()));
    assert!(
        first <= steps.len() / 2,
        "rclpy was matched only at step {first} of {}",
        steps.len()
    );
    assert_eq!(states, steps[first..], "a state lost, reordered or altered");
    // The controller takes states best effort (the newest counts): most get a control.
    assert!(seen["controls"].as_array().unwrap().len() >= (steps.len() - first) / 2);
    let statuses = seen["statuses"].to_string();
    for node in ["/cbfd/cbfd_plant", "/cbfd/cbfd_controller"] {
        assert!(
            statuses.contains(node),
            "{node} not on /diagnostics: {statuses}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
