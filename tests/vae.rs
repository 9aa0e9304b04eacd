//! `flowret train-vae` and `flowret embed` on real processes: a killed training resumes to the
//! same model, a killed embedding resumes to the same files, a new dataset is embedded alone
//! and equals a from-scratch run, `gc` removes old models' embeddings, SQL sees it all.

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;

fn train(root: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["train-vae", "--root", root.to_str().unwrap(), "--json"];
    args.extend_from_slice(TINY_VAE);
    args.extend_from_slice(extra);
    serde_json::from_slice(&run_ok(&args).stdout).expect("train-vae --json prints JSON")
}

fn embed(root: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["embed", "--root", root.to_str().unwrap(), "--json"];
    args.extend_from_slice(extra);
    serde_json::from_slice(&run_ok(&args).stdout).expect("embed --json prints JSON")
}

/// (relative path, sha256) of every Parquet file under `dir`.
fn hashes(dir: &Path) -> Vec<(String, String)> {
    parquet_files(dir)
        .into_iter()
        .map(|p| {
            (
                p.strip_prefix(dir).unwrap().display().to_string(),
                sha256(&std::fs::read(&p).unwrap()),
            )
        })
        .collect()
}

fn copy_dir(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&dst).unwrap();
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

fn checkpoint_exists(root: &Path) -> bool {
    has_checkpoint(&root.join("models/_runs"))
}

#[test]
fn killed_training_resumes_to_the_same_model_and_a_rerun_is_a_no_op() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    add_flow_dataset(&a, tmp.path(), "synth", 2, 5, 1);
    let b = tmp.path().join("b");
    std::fs::create_dir_all(&b).unwrap();
    copy_dir(&a, &b);
    let opts = ["--steps", "400", "--checkpoint-every", "20"];
    let whole = train(&a, &opts);
    let model = whole["model"]["model_id"].as_str().unwrap().to_string();
    assert_eq!(whole["run"]["units_run"], 1);

    let mut args: Vec<String> = ["train-vae", "--root", b.to_str().unwrap()]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(TINY_VAE.iter().chain(&opts).map(|s| s.to_string()));
    kill_once(&args, Duration::from_secs(120), || checkpoint_exists(&b));
    assert!(
        !b.join(format!("models/{model}")).exists(),
        "killed before it finished"
    );
    let resumed = train(&b, &opts);
    assert_eq!(
        resumed["model"]["model_id"],
        model.as_str(),
        "same weights after resuming"
    );
    let log =
        |r: &Path| std::fs::read(r.join(format!("vae_loss/model={model}/loss.parquet"))).unwrap();
    assert_eq!(sha256(&log(&a)), sha256(&log(&b)), "same loss log");
    assert!(
        !checkpoint_exists(&b),
        "the finished run's checkpoint is removed"
    );

    let again = train(&b, &opts);
    assert_eq!(again["run"]["units_skipped"], 1);
    assert_eq!(again["model"]["model_id"], model.as_str());

    // The loss log is a SQL table with train and validation rows for every step logged.
    let csv = sql_csv(
        &b,
        "SELECT split, count(*) AS n, max(step) AS last FROM vae_loss GROUP BY split ORDER BY split",
    );
    assert_eq!(csv, "split,n,last\ntrain,400,399\nvalidation,40,399\n");
    let png = image::open(b.join(format!("models/{model}/loss.png"))).unwrap();
    assert_eq!((png.width(), png.height()), (800, 450));
}

#[test]
fn killed_embedding_resumes_to_identical_files() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    // Large enough (1,440 rows) that the embedding outlives the poll below.
    add_flow_dataset(&a, tmp.path(), "synth", 6, 20, 2);
    train(&a, &["--steps", "20"]);
    let b = tmp.path().join("b");
    std::fs::create_dir_all(&b).unwrap();
    copy_dir(&a, &b);
    let whole = embed(&a, &["--threads", "1"]);
    assert_eq!(whole["units_run"], 6);
    let rows = sql_csv(
        &a,
        "SELECT (SELECT count(*) FROM flows) AS flows, (SELECT count(*) FROM embeddings) AS z",
    );
    assert_eq!(rows, "flows,z\n1440,1440\n", "one embedding per flow row");

    let args: Vec<String> = ["embed", "--root", b.to_str().unwrap(), "--threads", "1"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    // Killed once a unit's ledger record exists (its output may be committed a moment before
    // the record, and such a unit is rightly redone), so at least one unit is skipped after.
    let records = |root: &Path| {
        let mut n = 0;
        let mut stack = vec![root.join("_jobs/embed")];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
                let p = e.path();
                // The ledger's own folders and files (plans, worker markers) start with `_`.
                let own = e.file_name().to_string_lossy().starts_with('_');
                if p.is_dir() && !own {
                    stack.push(p);
                } else if !own && p.extension().is_some_and(|x| x == "json") {
                    n += 1;
                }
            }
        }
        n
    };
    kill_once(&args, Duration::from_secs(120), || records(&b) >= 1);
    let resumed = embed(&b, &["--threads", "2"]);
    assert!(resumed["units_skipped"].as_u64().unwrap() >= 1, "{resumed}");
    assert_eq!(hashes(&a.join("embeddings")), hashes(&b.join("embeddings")));

    // z is the encoder's mean: a fixed-size list of the latent width, finite.
    let z = sql_csv(
        &a,
        "SELECT min(array_length(z)) AS d, max(array_length(z)) AS dd FROM embeddings",
    );
    assert_eq!(z, "d,dd\n4,4\n");
}

#[test]
fn a_new_dataset_is_embedded_alone_and_equals_a_from_scratch_run_then_gc_drops_old_models() {
    let tmp = tempfile::tempdir().unwrap();
    let inc = tmp.path().join("inc");
    add_flow_dataset(&inc, tmp.path(), "first", 2, 5, 3);
    let model = train(&inc, &["--steps", "20"])["model"]["model_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(embed(&inc, &[])["units_run"], 2);
    add_flow_dataset(&inc, tmp.path(), "second", 3, 5, 4);
    let second = embed(&inc, &[]);
    assert_eq!(second["units_run"], 3, "{second}");
    assert_eq!(second["units_skipped"], 2);
    assert!(second["ran"]
        .as_array()
        .unwrap()
        .iter()
        .all(|u| u.as_str().unwrap().contains("/second/")));

    let scratch = tmp.path().join("scratch");
    add_flow_dataset(&scratch, &tmp.path().join("s"), "first", 2, 5, 3);
    add_flow_dataset(&scratch, &tmp.path().join("s"), "second", 3, 5, 4);
    std::fs::create_dir_all(scratch.join("models")).unwrap();
    copy_dir(&inc.join("models"), &scratch.join("models"));
    assert_eq!(embed(&scratch, &["--model", &model])["units_run"], 5);
    assert_eq!(
        hashes(&inc.join("embeddings")),
        hashes(&scratch.join("embeddings"))
    );

    // Another model embeds everything for itself; the old embeddings stay until gc.
    let other = train(&inc, &["--steps", "20", "--seed", "1"])["model"]["model_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(other, model);
    assert_eq!(embed(&inc, &[])["units_run"], 5);
    let per_model = sql_csv(
        &inc,
        "SELECT model, count(*) AS n FROM embeddings GROUP BY model ORDER BY n, model",
    );
    assert_eq!(per_model.lines().count(), 3, "{per_model}");
    let gc: serde_json::Value =
        serde_json::from_slice(&run_ok(&["gc", "--root", inc.to_str().unwrap(), "--json"]).stdout)
            .unwrap();
    assert_eq!(gc["kept_models"][0], other.as_str());
    assert_eq!(gc["removed_files"].as_array().unwrap().len(), 5);
    let left = sql_csv(&inc, "SELECT DISTINCT model FROM embeddings");
    assert_eq!(left, format!("model\n{other}\n"));
    assert_eq!(
        embed(&inc, &[])["units_skipped"],
        5,
        "gc left the kept model's records"
    );
}

#[test]
fn bad_requests_name_what_is_wrong() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("r");
    let out = run(&["train-vae", "--root", root.to_str().unwrap()]);
    assert!(!out.status.success() && !root.exists());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such folder"));
    std::fs::create_dir_all(&root).unwrap();
    let out = run(&["train-vae", "--root", root.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no flows table"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    add_flow_dataset(&root, tmp.path(), "synth", 1, 5, 5);
    let out = run(&["train-vae", "--root", root.to_str().unwrap(), "--pool", "3"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("pool 3"), "{err}");
    let out = run(&["embed", "--root", root.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no trained model"),
        "{err}"
    );
    let out = run(&[
        "embed",
        "--root",
        root.to_str().unwrap(),
        "--model",
        "feedbeef",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("feedbeef"), "{err}");
}

#[test]
fn the_papers_resnet18_architecture_trains_and_embeds_through_the_same_stages() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    add_flow_dataset(&root, tmp.path(), "a", 1, 3, 5);
    let r = root.to_str().unwrap();
    // Narrow widths (multiples of the 4 GroupNorm groups) keep the test quick; the layout is
    // ResNet-18's. 32x32 flows reach a 1x1 bottleneck.
    let out = run_ok(&[
        "train-vae",
        "--root",
        r,
        "--json",
        "--arch",
        "resnet18",
        "--channels",
        "4,4,8,8",
        "--pool",
        "1",
        "--latent",
        "4",
        "--batch",
        "4",
        "--steps",
        "6",
        "--eval-every",
        "3",
        "--checkpoint-every",
        "3",
        "--val-fraction",
        "0.3",
    ]);
    let t: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let m = &t["model"];
    assert_eq!(m["config"]["arch"], "resnet18");
    assert!(m["final_train_loss"].as_f64().unwrap().is_finite(), "{m}");
    assert!(m["forward_flops_per_sample"].as_u64().unwrap() > 0);
    let id = m["model_id"].as_str().unwrap();
    let e = embed(&root, &["--model", id]);
    let flows: u64 = sql_csv(&root, "SELECT count(*) FROM flows")
        .lines()
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(e["rows_written"], flows);
    assert_eq!(
        sql_csv(
            &root,
            &format!(
                "SELECT count(*) FROM embeddings WHERE model = '{id}' AND array_length(z) = 4"
            )
        )
        .lines()
        .nth(1)
        .unwrap(),
        flows.to_string()
    );
    // Widths that GroupNorm cannot split are refused before any work.
    let bad = run(&[
        "train-vae",
        "--root",
        r,
        "--arch",
        "resnet18",
        "--channels",
        "6,8,8,8",
        "--pool",
        "1",
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("GroupNorm"));
}
