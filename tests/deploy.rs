//! The deployment recipes under `deploy/`: every Kubernetes manifest parses as the Job it
//! claims to be (Indexed Jobs pass their completion count to the container), every Slurm
//! script passes `bash -n`, the Ray driver lists its commands, the Dockerfile copies what
//! exists, and every `flowret` command any of them runs names a real subcommand with real
//! flags.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{flowret, python_with_readers, run};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    v.sort();
    v
}

/// Checks that `argv` (without the program) names a subcommand whose `--help` lists every
/// flag it passes.
fn check_command(origin: &str, argv: &[String], help_cache: &mut BTreeMap<String, String>) {
    let sub = argv
        .first()
        .unwrap_or_else(|| panic!("{origin}: empty flowret command"));
    let help = help_cache.entry(sub.clone()).or_insert_with(|| {
        let out = run(&[sub, "--help"]);
        assert!(
            out.status.success(),
            "{origin}: `flowret {sub}` is not a command: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    });
    for flag in argv.iter().filter(|a| a.starts_with("--")) {
        let name = flag.split('=').next().unwrap();
        assert!(
            help.contains(&format!("{name} ")) || help.contains(&format!("{name}\n")),
            "{origin}: `flowret {sub}` has no flag {name}"
        );
    }
}

/// The flowret argv of each `srun "$FLOWRET" ...` line of a Slurm script (continuations
/// joined, quotes dropped).
fn slurm_commands(text: &str) -> Vec<Vec<String>> {
    let joined = text.replace("\\\n", " ");
    joined
        .lines()
        .filter_map(|l| l.trim().strip_prefix("srun \"$FLOWRET\""))
        .map(|rest| {
            rest.split_whitespace()
                .map(|t| t.trim_matches('"').to_string())
                .collect()
        })
        .collect()
}

#[test]
fn kubernetes_manifests_are_jobs_that_pass_their_count_and_run_real_commands() {
    let Some(py) = python_with_readers() else {
        return;
    };
    let dir = repo().join("deploy/kubernetes");
    let manifests = files(&dir, "yaml");
    assert!(manifests.len() >= 5, "{manifests:?}");
    // PyYAML comes with the test readers' environment (moto depends on it).
    let script = r#"
import json, sys, yaml
out = []
for path in sys.argv[1:]:
    docs = [d for d in yaml.safe_load_all(open(path)) if d]
    assert len(docs) == 1, (path, len(docs))
    job = docs[0]
    assert job["apiVersion"] == "batch/v1" and job["kind"] == "Job", path
    spec = job["spec"]
    pod = spec["template"]["spec"]
    assert pod["restartPolicy"] == "Never", path
    (c,) = pod["containers"]
    assert c["command"] == ["flowret"], path
    req = c["resources"]["requests"]
    assert "cpu" in req and "memory" in req, path
    env = {e["name"]: e.get("value") for e in c.get("env", [])}
    indexed = spec.get("completionMode") == "Indexed"
    if indexed:
        assert env.get("JOB_COMPLETION_COUNT") == str(spec["completions"]), (path, env)
    out.append({"path": path, "indexed": indexed, "args": c["args"]})
print(json.dumps(out))
"#;
    let out = Command::new(&py)
        .arg("-c")
        .arg(script)
        .args(&manifests)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "manifests: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let jobs: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let mut help = BTreeMap::new();
    let mut indexed_stages = Vec::new();
    for j in &jobs {
        let args: Vec<String> = j["args"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_str().unwrap().to_string())
            .collect();
        if j["indexed"].as_bool().unwrap() {
            indexed_stages.push(args[0].clone());
            assert!(
                !args.iter().any(|a| a == "--shard"),
                "{}: an Indexed Job takes its shard from the environment",
                j["path"]
            );
        }
        check_command(j["path"].as_str().unwrap(), &args, &mut help);
    }
    indexed_stages.sort();
    assert_eq!(
        indexed_stages,
        ["embed", "flow", "ingest", "policy-samples"]
    );
}

#[test]
fn slurm_scripts_parse_and_run_real_commands() {
    let dir = repo().join("deploy/slurm");
    let mut help = BTreeMap::new();
    let mut arrays = 0;
    for path in files(&dir, "sbatch").into_iter().chain(files(&dir, "sh")) {
        let ok = Command::new("bash").arg("-n").arg(&path).status().unwrap();
        assert!(ok.success(), "bash -n {}", path.display());
        let text = std::fs::read_to_string(&path).unwrap();
        if path.extension().is_some_and(|e| e == "sbatch") {
            let cmds = slurm_commands(&text);
            assert_eq!(cmds.len(), 1, "{}: one flowret command", path.display());
            check_command(&path.display().to_string(), &cmds[0], &mut help);
            if text.contains("#SBATCH --array=") {
                arrays += 1;
            }
        }
    }
    assert_eq!(
        arrays, 4,
        "ingest, flow, embed and policy-samples run as arrays"
    );
}

#[test]
fn the_ray_driver_lists_real_commands_one_per_shard() {
    let py = std::env::var("FLOWRET_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&py)
        .arg(repo().join("deploy/ray/driver.py"))
        .args([
            "--root",
            "s3://b/r",
            "--dataset",
            "d",
            "--source",
            "/src",
            "--workers",
            "3",
            "--print",
        ])
        .output();
    let Ok(out) = out else {
        eprintln!("SKIPPED: no {py} to run the Ray driver");
        return;
    };
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stages: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = stages
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "ingest",
            "flow",
            "train-vae",
            "embed",
            "retrieve",
            "policy-samples",
            "train-policy"
        ]
    );
    let mut help = BTreeMap::new();
    for s in &stages {
        let cmds = s["commands"].as_array().unwrap();
        let sharded =
            ["ingest", "flow", "embed", "policy-samples"].contains(&s["stage"].as_str().unwrap());
        assert_eq!(cmds.len(), if sharded { 3 } else { 1 }, "{s}");
        for (i, c) in cmds.iter().enumerate() {
            let argv: Vec<String> = c
                .as_array()
                .unwrap()
                .iter()
                .skip(1)
                .map(|a| a.as_str().unwrap().to_string())
                .collect();
            if sharded {
                let at = argv.iter().position(|a| a == "--shard").unwrap();
                assert_eq!(argv[at + 1], format!("{i}/3"));
            }
            check_command("deploy/ray/driver.py", &argv, &mut help);
        }
    }
}

#[test]
fn the_dockerfile_builds_in_two_stages_from_files_that_exist() {
    let text = std::fs::read_to_string(repo().join("deploy/Dockerfile")).unwrap();
    let froms: Vec<&str> = text.lines().filter(|l| l.starts_with("FROM ")).collect();
    assert_eq!(
        froms.len(),
        2,
        "a build stage and a runtime stage: {froms:?}"
    );
    assert!(froms[0].ends_with(" AS build") && froms[1].contains("slim"));
    assert!(text.contains("cargo build --release --locked"));
    for l in text
        .lines()
        .filter(|l| l.starts_with("COPY ") && !l.contains("--from"))
    {
        let parts: Vec<&str> = l.split_whitespace().collect();
        for src in &parts[1..parts.len() - 1] {
            assert!(
                repo().join(src).exists(),
                "Dockerfile copies {src}, which is missing"
            );
        }
    }
    assert!(text.contains("ENTRYPOINT [\"flowret\"]"));
}

#[test]
fn a_worker_with_an_index_but_no_count_stops_instead_of_running_every_unit() {
    let tmp = tempfile::tempdir().unwrap();
    let out = flowret()
        .args(["flow", "--root", tmp.path().to_str().unwrap(), "--json"])
        .env("JOB_COMPLETION_INDEX", "1")
        .env_remove("JOB_COMPLETION_COUNT")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("JOB_COMPLETION_COUNT is not set"), "{err}");
}
