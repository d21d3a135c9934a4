//! Recordings, decoded with Rerun's own code; the recorder never slows the plant.

mod common;

use common::*;
use serde_json::Value;
use std::time::Duration;

#[test]
fn simulate_writes_a_recording_with_the_scene_and_every_step() {
    let d = Domain::new("rrd");
    let dir = d.temp_dir();
    let rrd = dir.join("sim.rrd");
    let args = [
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
        "4",
    ];
    let mut with_record: Vec<&str> = args.to_vec();
    with_record.extend(["--record", rrd.to_str().unwrap(), "--json"]);
    let (code, out, err) = Proc::spawn(d.command(&with_record)).finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let steps = v["steps"].as_u64().unwrap() as usize;
    let rows = decode(&rrd);
    for e in [
        // The mirror that draws x2 upward in Rerun's 2-D view.
        "/world",
        "/world/obstacles",
        "/world/goal",
        "/world/x0",
        "/world/vehicle",
        "/world/vehicle/heading",
        "/world/trajectory/1",
        "/world/trajectory/2",
        "/plots/control/u/u",
        "/plots/control/u/u_ref",
        "/plots/w",
        "/plots/h/h_min",
        "/plots/h/obstacle_3",
        "/events",
    ] {
        assert!(
            rows.contains_key(e),
            "{e} missing: {:?}",
            rows.keys().collect::<Vec<_>>()
        );
    }
    assert_eq!(rows["/plots/control/u/u"], steps, "one u per step");
    assert_eq!(rows["/world/vehicle"], steps);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn up_with_a_recorder_records_every_step_or_counts_what_it_dropped() {
    up_with_a_recorder(&[]);
}

#[test]
fn a_recording_without_the_footer_holds_the_same_steps() {
    // The long-recording mode (no chunk manifest kept in memory) is still valid RRD.
    up_with_a_recorder(&["--record-no-footer"]);
}

fn up_with_a_recorder(extra: &[&str]) {
    let d = Domain::new("uprec");
    let dir = d.temp_dir();
    let rrd = dir.join("up.rrd");
    let mut args = vec![
        "up",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &d.instance,
        "--policy",
        "exact",
        "--clock",
        "lockstep",
        "--strict",
        "--episodes",
        "3",
        "--record",
        rrd.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    let (code, out, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["deadline_misses"], 0);
    let steps = v["steps"].as_u64().unwrap() as usize;
    let line = err
        .lines()
        .find(|l| l.contains("[record]") && l.contains("steps recorded"))
        .expect(&err);
    let nums: Vec<usize> = line
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    let (recorded, dropped) = (nums[0], nums[1]);
    assert_eq!(recorded + dropped, steps, "{line}");
    // A recorder that drops everything would count right too: most steps must land.
    assert!(2 * recorded >= steps, "{line}");
    let rows = decode(&rrd);
    assert_eq!(rows["/plots/control/u/u"], recorded);
    for ep in 1..=3 {
        assert!(
            rows.contains_key(&format!("/world/trajectory/{ep}")),
            "{:?}",
            rows.keys().collect::<Vec<_>>()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn the_run_finishes_every_episode_when_its_recorder_is_killed() {
    let d = Domain::new("rkill");
    let dir = d.temp_dir();
    let rrd = dir.join("killed.rrd");
    let mut up = Proc::spawn(d.command(&[
        "up",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &d.instance,
        "--policy",
        "exact",
        "--clock",
        "lockstep",
        "--strict",
        "--episodes",
        "40",
        "--record",
        rrd.to_str().unwrap(),
        "--json",
    ]));
    let rec = pid_in(
        &up.wait_for_line("record started", Duration::from_secs(20))
            .unwrap(),
    );
    up.wait_for_line("plant started", Duration::from_secs(20))
        .unwrap();
    // The kill lands while the plant steps.
    assert!(
        d.wait_for_steps(10, Duration::from_secs(60)),
        "the plant never stepped"
    );
    // SAFETY: kill(2) on the recorder of the supervisor this test started.
    unsafe { libc::kill(rec, libc::SIGKILL) };
    let (code, out, err) = up.finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 40);
    assert_eq!(v["deadline_misses"], 0, "{v}");
    assert_eq!(v["controller_restarts"], 0);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// Four inputs, eight states, two robots and barriers written as expressions, through
/// real processes: one control plot per input, both robots on the map, and the
/// boundary of every barrier that reads one robot's position traced on it.
#[test]
fn up_on_the_robot_team_records_every_input_and_traces_its_barriers() {
    let d = Domain::new("uprobots");
    let dir = d.temp_dir();
    let rrd = dir.join("robots.rrd");
    let args = [
        "up",
        "--config",
        "config/robot_team.toml",
        "--instance",
        &d.instance,
        "--policy",
        "exact",
        "--clock",
        "lockstep",
        "--strict",
        "--episodes",
        "1",
        "--record",
        rrd.to_str().unwrap(),
        "--json",
    ];
    let (code, out, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["collisions"], 0, "{out}");
    let rows = decode(&rrd);
    let keys = || format!("{:?}", rows.keys().collect::<Vec<_>>());
    for input in ["a1x", "a1y", "a2x", "a2y"] {
        for series in ["u", "u_ref"] {
            let path = format!("/plots/control/{input}/{series}");
            assert!(rows.contains_key(&path), "{path} missing: {}", keys());
        }
    }
    for b in [
        "robot1_obstacle_a",
        "robot1_obstacle_b",
        "robot2_obstacle_a",
        "robot2_obstacle_b",
    ] {
        let path = format!("/world/barriers/{b}");
        assert!(rows.contains_key(&path), "{path} missing: {}", keys());
    }
    // The pair's separation reads both robots' positions: no single plane shows it.
    assert!(!rows.contains_key("/world/barriers/separation"));
    assert!(rows.contains_key("/world/trajectory/1"), "{}", keys());
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}
