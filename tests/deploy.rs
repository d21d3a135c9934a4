//! The cluster files of `deploy/` run what the CLI accepts: the Kubernetes Jobs'
//! commands, with each completion index, and the Slurm scripts, run by bash with each
//! array task id; with a tiny episode count, then merged. (`.ci/run` also submits the
//! Slurm files to a real one-node cluster: `deploy/slurm/ci-check.sh`.)

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cbfd-deploy-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The value of `key: N` in a YAML text (the first).
fn yaml_number(text: &str, key: &str) -> usize {
    text.lines()
        .find_map(|l| l.trim().strip_prefix(&format!("{key}:")))
        .unwrap_or_else(|| panic!("no {key}"))
        .trim()
        .parse()
        .unwrap()
}

/// Every container's `command: [..]` (written as a flow sequence, which is JSON).
fn yaml_commands(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .filter_map(|l| l.trim().strip_prefix("command:"))
        .map(|c| serde_json::from_str(c.trim()).expect("command is a flow sequence"))
        .collect()
}

fn run(args: &[String], env: &[(&str, String)]) {
    let out = Command::new(env!("CARGO_BIN_EXE_cbfd"))
        .args(args)
        .env_remove("JOB_COMPLETION_INDEX")
        .env_remove("SLURM_ARRAY_TASK_ID")
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The merged `evaluate.json` in `dir`: every cell holds `episodes`.
fn check_merged(dir: &Path, episodes: u64) {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("evaluate.json")).unwrap()).unwrap();
    let cells = v.as_array().unwrap();
    assert!(!cells.is_empty());
    for c in cells {
        assert_eq!(c["episodes"], episodes, "{c}");
    }
}

#[test]
fn the_kubernetes_jobs_run_and_merge() {
    let results = scratch("k8s");
    let job = std::fs::read_to_string(root().join("deploy/k8s/evaluate.yaml")).unwrap();
    let merge = std::fs::read_to_string(root().join("deploy/k8s/merge.yaml")).unwrap();
    let completions = yaml_number(&job, "completions");
    assert_eq!(yaml_number(&job, "parallelism"), completions);
    let localize = |cmd: &[String]| -> Vec<String> {
        assert_eq!(cmd[0], "cbfd");
        let mut a: Vec<String> = cmd[1..]
            .iter()
            .map(|s| {
                s.replace(
                    "/opt/cbfd/config",
                    &root().join("config").display().to_string(),
                )
                .replace("/results", &results.display().to_string())
            })
            .collect();
        if let Some(i) = a.iter().position(|s| s == "--episodes") {
            a[i + 1] = (2 * completions + 1).to_string();
        }
        a
    };
    let shard = &yaml_commands(&job)[0];
    assert!(
        shard
            .join(" ")
            .contains(&format!("--shard auto/{completions}")),
        "the shard count and completions disagree: {shard:?}"
    );
    for k in 0..completions {
        run(&localize(shard), &[("JOB_COMPLETION_INDEX", k.to_string())]);
    }
    run(&localize(&yaml_commands(&merge)[0]), &[]);
    check_merged(&results.join("merged"), 2 * completions as u64 + 1);
    let _ = std::fs::remove_dir_all(&results);
}

#[test]
fn the_slurm_scripts_run_and_merge() {
    let results = scratch("slurm");
    let script = root().join("deploy/slurm/evaluate.sbatch");
    let text = std::fs::read_to_string(&script).unwrap();
    let array = text
        .lines()
        .find_map(|l| l.strip_prefix("#SBATCH --array=0-"))
        .expect("an array job");
    let tasks: usize = array.trim().parse::<usize>().unwrap() + 1;
    assert!(
        text.contains(&format!("SHARDS={tasks}\n")),
        "--array and SHARDS disagree"
    );
    let env = |extra: &[(&'static str, String)]| {
        let mut e = vec![
            ("CBFD", env!("CARGO_BIN_EXE_cbfd").to_string()),
            (
                "CONFIG",
                root()
                    .join("config/water_vehicle.toml")
                    .display()
                    .to_string(),
            ),
            ("EPISODES", tasks.to_string()),
            ("RESULTS", results.display().to_string()),
        ];
        e.extend_from_slice(extra);
        e
    };
    let bash = |script: &Path, env: Vec<(&'static str, String)>| {
        let out = Command::new("bash")
            .arg(script)
            .env_remove("JOB_COMPLETION_INDEX")
            .env_remove("SLURM_ARRAY_TASK_ID")
            .envs(env)
            .current_dir(root())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    for k in 0..tasks {
        bash(&script, env(&[("SLURM_ARRAY_TASK_ID", k.to_string())]));
    }
    bash(&root().join("deploy/slurm/merge.sbatch"), env(&[]));
    check_merged(&results.join("merged"), tasks as u64);
    let _ = std::fs::remove_dir_all(&results);
}

/// The Dockerfile's text names what the jobs use: the binary on the PATH and the
/// configs where the Kubernetes commands look for them. No image is built here: its
/// base image comes from a container registry, which this machine does not reach.
#[test]
fn the_dockerfile_copies_what_the_jobs_name() {
    let docker = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    assert!(docker.contains("COPY config /opt/cbfd/config"));
    assert!(docker.contains("/usr/local/bin/cbfd"));
    let job = std::fs::read_to_string(root().join("deploy/k8s/evaluate.yaml")).unwrap();
    for cmd in yaml_commands(&job) {
        for a in cmd.iter().filter(|a| a.starts_with("/opt/cbfd/config/")) {
            let local = root().join(a.trim_start_matches("/opt/cbfd/"));
            assert!(local.exists(), "{a} is not in config/");
        }
    }
}
