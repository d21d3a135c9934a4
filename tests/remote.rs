//! Remote viewing: `cbfd up --record-connect` streams the recording over gRPC to
//! Rerun's own server (`rerun`, the CLI a viewer's machine runs), here started by the
//! test with `--save`, so that what it received is read back with Rerun's decoder.
//!
//! It needs the `rerun` CLI of the pinned version (`pip install rerun-sdk==0.36.3`),
//! so it is left out of the plain `cargo test`; `.ci/run` installs the CLI and runs it
//! with `--ignored`.

mod common;

use common::{decode, Domain, Proc};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A free TCP port on loopback (bound, read, released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
#[ignore = "needs the rerun CLI (pip install rerun-sdk==0.36.3); .ci/run runs it"]
fn up_streams_its_recording_to_a_real_rerun_server() {
    let d = Domain::new("remote");
    let dir = d.temp_dir();
    let received = dir.join("received.rrd");
    let port = free_port();
    let mut command = Command::new("rerun");
    command
        .args(["--bind", "127.0.0.1", "--port", &port.to_string(), "--save"])
        .arg(&received)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    // SAFETY: only signal(2), async-signal-safe, between fork and exec. A test run
    // from a background job inherits SIGINT ignored; the server must hear the
    // SIGINT that ends it below.
    unsafe {
        use std::os::unix::process::CommandExt;
        command.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut server = command
        .spawn()
        .expect("the rerun CLI: pip install rerun-sdk==0.36.3");
    let end = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < end, "the rerun server did not listen");
        std::thread::sleep(Duration::from_millis(50));
    }
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let (code, out, err) = Proc::spawn(d.command(&[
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
        "2",
        "--record-connect",
        &url,
        "--json",
    ]))
    .finish(Duration::from_secs(180));
    // SAFETY: kill(2) on the server this test started; on SIGINT it writes out the file.
    unsafe { libc::kill(server.id() as i32, libc::SIGINT) };
    let status = server.wait().unwrap();
    assert_eq!(code, Some(0), "{err}");
    // Ended by the signal: 130 is its exit status for Ctrl-C.
    assert!(status.success() || status.code() == Some(130), "{status:?}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let line = err
        .lines()
        .find(|l| l.contains("[record]") && l.contains("steps recorded"))
        .expect(&err);
    let recorded: usize = line
        .split_whitespace()
        .find_map(|w| w.parse().ok())
        .expect(line);
    assert!(recorded > 0 && recorded <= v["steps"].as_u64().unwrap() as usize);
    // What the server received: the scene and every step the recorder sent.
    let rows = decode(&received);
    assert_eq!(rows.get("/plots/control/u/u"), Some(&recorded), "{rows:?}");
    for ep in 1..=2 {
        assert!(
            rows.contains_key(&format!("/world/trajectory/{ep}")),
            "{:?}",
            rows.keys().collect::<Vec<_>>()
        );
    }
    assert!(
        rows.keys().any(|k| k.starts_with("/world/obstacles")),
        "{rows:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}
