//! Helpers for tests that start real processes: each test gets its own iceoryx2
//! prefix and instance, ends only the processes it started (by id), and checks
//! that nothing of its prefix is left behind.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn config(name: &str) -> String {
    root().join("config").join(name).display().to_string()
}

/// An isolated iceoryx2 domain for one test.
pub struct Domain {
    pub prefix: String,
    pub instance: String,
}

impl Domain {
    pub fn new(tag: &str) -> Domain {
        let n = COUNTER.fetch_add(1, Ordering::SeqCst);
        Domain {
            prefix: format!("cbfdt{}x{n}{tag}_", std::process::id()),
            instance: format!("{tag}{n}"),
        }
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_cbfd"));
        c.args(args)
            .env("CBFD_IOX_PREFIX", &self.prefix)
            .current_dir(root())
            .stdin(Stdio::null());
        c
    }

    /// Files of this domain in /dev/shm and iceoryx2's folder, but for the domain's
    /// node counter: iceoryx2 keeps that one file per domain on purpose, and removes
    /// it only through `iceoryx2::testing`. This domain's `Drop` removes every file of
    /// its prefix, that one too.
    pub fn leftovers(&self) -> Vec<String> {
        let suffix = iceoryx2::config::Config::default()
            .global
            .node
            .global_mgmt_suffix
            .to_string();
        let mut found = Vec::new();
        for dir in ["/dev/shm", "/tmp/iceoryx2"] {
            walk(Path::new(dir), &self.prefix, &mut found);
        }
        found.retain(|f| !f.ends_with(&suffix));
        found
    }

    /// A scratch folder of this test's own (the caller removes it when it passes).
    pub fn temp_dir(&self) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cbfd-{}", self.prefix));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Waits until the domain's plant has published `steps` steps of telemetry
    /// (counted from now); false when `timeout` passes first.
    pub fn wait_for_steps(&self, steps: usize, timeout: Duration) -> bool {
        self.wait_for_steps_of(0, steps, timeout)
    }

    /// [`Domain::wait_for_steps`] for plant `plant` of `up --plants N`.
    pub fn wait_for_steps_of(&self, plant: usize, steps: usize, timeout: Duration) -> bool {
        use cbfd_daemon::services::{self, topic};
        let inst = self.instance();
        let node = inst.node("test-watch").unwrap();
        let telemetry: services::Sub<cbfd_daemon::wire::TelemetryMsg> =
            services::subscriber(&inst, &node, &topic::of_plant(topic::TELEMETRY, plant)).unwrap();
        let end = Instant::now() + timeout;
        let mut seen = 0;
        while Instant::now() < end {
            while let Ok(Some(_)) = telemetry.receive() {
                seen += 1;
            }
            if seen >= steps {
                return true;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        false
    }

    /// Waits until the domain's plant subscribes to its commands (it serves).
    pub fn wait_for_plant(&self, timeout: Duration) -> bool {
        use cbfd_daemon::services::{self, topic};
        let inst = self.instance();
        let node = inst.node("test-watch").unwrap();
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if services::subscriber_count::<cbfd_daemon::wire::PlantCommand>(
                &inst,
                &node,
                topic::PLANT_COMMAND,
            )
            .unwrap()
                > 0
            {
                return true;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        false
    }

    /// Uses the daemon crate in this process with this domain (no environment
    /// variable: tests run in parallel threads).
    pub fn instance(&self) -> cbfd_daemon::services::Instance {
        cbfd_daemon::services::Instance::with_prefix(&self.instance, Some(&self.prefix)).unwrap()
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        // Whatever a failed test left: its own prefix only.
        let mut files = Vec::new();
        for dir in ["/dev/shm", "/tmp/iceoryx2"] {
            walk(Path::new(dir), &self.prefix, &mut files);
        }
        for f in files {
            let _ = std::fs::remove_file(f);
        }
    }
}

fn walk(dir: &Path, prefix: &str, out: &mut Vec<String>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            walk(&p, prefix, out);
        } else if e.file_name().to_string_lossy().starts_with(prefix) {
            out.push(p.display().to_string());
        }
    }
}

/// A started process, killed by its id when dropped if still running.
pub struct Proc {
    pub child: Child,
    pub stderr_lines: mpsc::Receiver<String>,
    pub stderr_log: Vec<String>,
}

impl Proc {
    pub fn spawn(mut cmd: Command) -> Proc {
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("spawn cbfd");
        let err = child.stderr.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc {
            child,
            stderr_lines: rx,
            stderr_log: Vec::new(),
        }
    }

    /// Whether it has not exited yet.
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Waits for a stderr line containing `needle`; returns it.
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> Option<String> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            match self.stderr_lines.recv_timeout(Duration::from_millis(20)) {
                Ok(line) => {
                    self.stderr_log.push(line.clone());
                    if line.contains(needle) {
                        return Some(line);
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(_) => return None,
            }
        }
        None
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on a process this test started and has not reaped.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Waits for exit; returns the exit code, stdout and all stderr.
    pub fn finish(mut self, timeout: Duration) -> (Option<i32>, String, String) {
        let end = Instant::now() + timeout;
        let mut out = String::new();
        let mut stdout = self.child.stdout.take().unwrap();
        let reader = std::thread::spawn(move || {
            use std::io::Read;
            let mut s = String::new();
            let _ = stdout.read_to_string(&mut s);
            s
        });
        let code = loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                break st.code();
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                let _ = self.child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if let Ok(s) = reader.join() {
            out = s;
        }
        while let Ok(l) = self.stderr_lines.recv_timeout(Duration::from_millis(50)) {
            self.stderr_log.push(l);
        }
        (code, out, self.stderr_log.join("\n"))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The pid in a line like `[up] controller started (pid 123)`.
pub fn pid_in(line: &str) -> i32 {
    let start = line.find("(pid ").expect("pid in line") + 5;
    line[start..]
        .trim_end_matches(')')
        .trim()
        .parse()
        .expect("a pid")
}

pub fn alive(pid: i32) -> bool {
    // A zombie counts as gone: it runs no code and holds no files.
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => s.split_whitespace().nth(2).is_none_or(|st| st != "Z"),
        Err(_) => false,
    }
}

/// Starts `cbfd controller --policy exact` in the domain and waits until it serves.
pub fn start_controller(d: &Domain) -> Proc {
    let mut ctl = Proc::spawn(d.command(&[
        "controller",
        "--config",
        "config/water_vehicle.toml",
        "--instance",
        &d.instance,
        "--policy",
        "exact",
    ]));
    ctl.wait_for_line("event-driven", Duration::from_secs(20))
        .expect("controller up");
    ctl
}

/// Stops a controller by its id and checks it exited cleanly, leaving nothing.
pub fn stop_controller(ctl: Proc, d: &Domain) {
    ctl.signal(libc::SIGTERM);
    let (code, _, err) = ctl.finish(Duration::from_secs(5));
    assert_eq!(code, Some(0), "{err}");
    // The controller, the last process of the domain, removed its segment on the way
    // out: nothing of the domain is left.
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// Entity path -> number of rows logged on it, from an .rrd file.
pub fn decode(path: &Path) -> std::collections::BTreeMap<String, usize> {
    use re_log_encoding::DecoderApp;
    use rerun::external::re_log_types::LogMsg;
    let file = std::fs::File::open(path).unwrap();
    let msgs = DecoderApp::decode_eager(std::io::BufReader::new(file)).expect("a valid .rrd");
    let mut rows = std::collections::BTreeMap::new();
    for msg in msgs {
        if let LogMsg::ArrowMsg(_, arrow) = msg.expect("decodes") {
            let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).expect("a chunk");
            *rows.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
        }
    }
    rows
}

/// Two step traces (`--trace` CSV) equal line for line, each line the same bits; a
/// trace of more than 500 steps, so that the episodes really ran.
pub fn assert_same_trace(a: &Path, b: &Path) {
    let a = std::fs::read_to_string(a).unwrap();
    let b = std::fs::read_to_string(b).unwrap();
    assert!(a.lines().count() > 500);
    for (i, (la, lb)) in a.lines().zip(b.lines()).enumerate() {
        assert_eq!(la, lb, "step {i} differs");
    }
    assert_eq!(a.lines().count(), b.lines().count());
}
