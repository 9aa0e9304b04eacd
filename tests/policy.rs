//! Policy training from a manifest, closed-loop evaluation and the report, on a small peg-world
//! root (ProprioRetrieval's manifest, so no VAE is needed): the real binary end to end.

mod common;

use std::path::{Path, PathBuf};

use common::*;

/// A tiny network and schedule so each training takes seconds.
const TINY_POLICY: &[&str] = &[
    "--image-side",
    "32",
    "--channels",
    "8,16",
    "--flow-side",
    "16",
    "--hidden",
    "32",
    "--batch",
    "8",
    "--lr",
    "1e-3",
];

/// Peg world (2 target, 2 useful, 2 adversarial demos at 64x64), ingested, with 32x32 flows
/// at k = 2 and a ProprioRetrieval manifest (delta 0.5) named `pr`.
fn peg_root(work: &Path) -> PathBuf {
    let src = work.join("src");
    run_ok(&[
        "demo-data",
        "--out",
        src.to_str().unwrap(),
        "--size",
        "64",
        "--target",
        "2",
        "--useful",
        "2",
        "--adversarial",
        "2",
        "--seed",
        "5",
    ]);
    let root = work.join("root");
    ingest_json(&root, "tgt", &[], &[&src.join("peg_world_target/1.0.0")]);
    ingest_json(&root, "pri", &[], &[&src.join("peg_world_prior/1.0.0")]);
    let r = root.to_str().unwrap();
    run_ok(&["flow", "--root", r, "--size", "32", "--k", "2"]);
    run_ok(&[
        "retrieve", "--root", r, "--target", "tgt", "--prior", "pri", "--method", "proprio",
        "--delta", "0.5", "--run", "pr",
    ]);
    root
}

fn train(root: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["train-policy", "--root", root.to_str().unwrap(), "--json"];
    args.extend_from_slice(TINY_POLICY);
    args.extend_from_slice(extra);
    serde_json::from_slice(&run_ok(&args).stdout).expect("train-policy --json prints JSON")
}

fn fails(root: &Path, extra: &[&str]) -> String {
    let mut args = vec!["train-policy", "--root", root.to_str().unwrap()];
    args.extend_from_slice(TINY_POLICY);
    args.extend_from_slice(extra);
    let out = run(&args);
    assert!(!out.status.success(), "{extra:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn policies_train_from_a_manifest_resume_after_kill_and_evaluate_in_closed_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let root = peg_root(tmp.path());
    let r = root.to_str().unwrap();
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("retrievals/pr/summary.json")).unwrap())
            .unwrap();
    let (n_target, n_retrieved) = (
        summary["n_target"].as_u64().unwrap(),
        summary["retrieved"].as_u64().unwrap(),
    );

    // One sample per manifest row, each with the whole chunk and a flow.
    let full = train(
        &root,
        &["--manifest", "pr", "--name", "full", "--steps", "40"],
    );
    assert_eq!(
        full["samples"]["rows_written"],
        n_target + n_retrieved,
        "{full}"
    );
    let p = &full["policy"];
    assert_eq!(p["target_samples"], n_target);
    assert_eq!(p["retrieved_samples"], n_retrieved);
    assert_eq!(p["config"]["chunk"], 8);
    assert_eq!(p["config"]["camera_height"], 64);
    let samples = sql_csv(
        &root,
        "SELECT count(*) AS n, max(step) AS last, min(bc_mse) > 0 AS positive FROM policy_loss WHERE policy = 'full'",
    );
    assert_eq!(samples.lines().nth(1).unwrap(), "40,39,true", "{samples}");
    assert!(image::open(root.join("policies/full/loss.png")).is_ok());

    // Same seed, same options: the same weights; the samples are shared, not prepared again.
    let again = train(
        &root,
        &["--manifest", "pr", "--name", "again", "--steps", "40"],
    );
    assert_eq!(again["samples"]["units_run"], 0, "{again}");
    assert_eq!(
        std::fs::read(root.join("policies/full/policy.safetensors")).unwrap(),
        std::fs::read(root.join("policies/again/policy.safetensors")).unwrap()
    );

    // Killed mid-training and resumed: the same weights and loss log as the run above.
    let args: Vec<String> = [
        "train-policy",
        "--root",
        r,
        "--manifest",
        "pr",
        "--name",
        "killed",
        "--steps",
        "400",
        "--checkpoint-every",
        "5",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(TINY_POLICY.iter().map(|s| s.to_string()))
    .collect();
    let runs = root.join("policies/_runs");
    kill_once(&args, std::time::Duration::from_secs(120), || {
        has_checkpoint(&runs)
    });
    assert!(!root.join("policies/killed/policy.safetensors").exists());
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    run_ok(&refs);
    let uninterrupted = train(
        &root,
        &[
            "--manifest",
            "pr",
            "--name",
            "straight",
            "--steps",
            "400",
            "--checkpoint-every",
            "5",
        ],
    );
    assert_eq!(uninterrupted["run"]["units_run"], 1);
    assert_eq!(
        std::fs::read(root.join("policies/killed/policy.safetensors")).unwrap(),
        std::fs::read(root.join("policies/straight/policy.safetensors")).unwrap(),
        "a resumed run ends with the uninterrupted run's weights"
    );
    let log = |name: &str| {
        sql_csv(
            &root,
            &format!("SELECT step, loss, bc_mse, flow_mse FROM policy_loss WHERE policy = '{name}' ORDER BY step"),
        )
    };
    assert_eq!(log("killed"), log("straight"));

    // The target alone (BC) and flow loss only on retrieved samples are both accepted.
    let bc = train(
        &root,
        &[
            "--manifest",
            "pr",
            "--name",
            "bc",
            "--steps",
            "10",
            "--target-share",
            "1",
            "--flow-weight",
            "0",
        ],
    );
    assert_eq!(bc["policy"]["retrieved_samples"], 0);
    train(
        &root,
        &[
            "--manifest",
            "pr",
            "--name",
            "flowonly",
            "--steps",
            "10",
            "--retrieved-actions",
            "false",
        ],
    );

    // The diffusion head trains, is stored with its config, and acts in closed loop; the MLP
    // runs' options leave the head out, so their run ids predate the switch.
    let ddpm = train(
        &root,
        &[
            "--manifest",
            "pr",
            "--name",
            "ddpm",
            "--steps",
            "20",
            "--head",
            "diffusion",
        ],
    );
    assert_eq!(ddpm["policy"]["config"]["head"], "diffusion", "{ddpm}");
    assert_eq!(ddpm["policy"]["config"]["diffusion_steps"], 20);
    assert_eq!(ddpm["policy"]["options"]["head"], "diffusion");
    assert!(full["policy"]["options"].get("head").is_none(), "{full}");
    assert_eq!(full["policy"]["config"]["head"], "mlp");
    assert!(fails(
        &root,
        &[
            "--manifest",
            "pr",
            "--head",
            "diffusion",
            "--diffusion-steps",
            "0"
        ]
    )
    .contains("at least one denoising step"));
    // The accelerator encoder (GroupNorm ResNet-18 on candle's convolutions) trains too, with
    // ResNet-18's widths whatever --channels says.
    let resnet = train(
        &root,
        &[
            "--manifest",
            "pr",
            "--name",
            "resnet",
            "--steps",
            "3",
            "--encoder",
            "resnet18",
        ],
    );
    assert_eq!(
        resnet["policy"]["config"]["encoder"], "resnet18",
        "{resnet}"
    );
    assert_eq!(
        resnet["policy"]["config"]["channels"],
        serde_json::json!([64, 128, 256, 512])
    );
    assert!(resnet["policy"]["parameters"].as_u64().unwrap() > 10_000_000);

    // Closed loop: every episode accounted for, the interval brackets the rate, strips decode,
    // and a second evaluation of the same weights is the same report.
    let eval = |policy: &str| -> serde_json::Value {
        serde_json::from_slice(
            &run_ok(&[
                "eval-policy",
                "--root",
                r,
                "--policy",
                policy,
                "--episodes",
                "4",
                "--max-steps",
                "40",
                "--strips",
                "2",
                "--json",
            ])
            .stdout,
        )
        .unwrap()
    };
    let e = eval("straight");
    assert_eq!(e["outcomes"].as_array().unwrap().len(), 4);
    let rate = e["success_rate"].as_f64().unwrap();
    let (lo, hi) = (
        e["ci95"][0].as_f64().unwrap(),
        e["ci95"][1].as_f64().unwrap(),
    );
    assert!(lo <= rate && rate <= hi && hi <= 1.0, "{e}");
    assert!(e["outcomes"]
        .as_array()
        .unwrap()
        .iter()
        .all(|o| o["steps"].as_u64().unwrap() <= 40));
    for s in e["strips"].as_array().unwrap() {
        let img = image::open(root.join(s.as_str().unwrap())).unwrap();
        assert_eq!(img.height(), 64);
    }
    assert_eq!(eval("straight"), e);
    let d = eval("ddpm");
    assert_eq!(d["outcomes"].as_array().unwrap().len(), 4, "{d}");
    std::fs::remove_file(root.join("policies/ddpm/eval/peg-world.json")).unwrap();
    assert_eq!(eval("ddpm"), d, "diffusion sampling is seeded");

    // The report: every figure it references exists and decodes.
    let out = run_ok(&["report", "--root", r, "--run", "pr"]);
    let page = PathBuf::from(String::from_utf8(out.stdout).unwrap().trim());
    let html = std::fs::read_to_string(&page).unwrap();
    let srcs: Vec<&str> = html
        .split("src=\"")
        .skip(1)
        .filter_map(|s| s.split('"').next())
        .collect();
    assert!(srcs.len() >= 5, "{html}");
    for s in &srcs {
        image::open(page.parent().unwrap().join(s)).unwrap_or_else(|e| panic!("{s}: {e}"));
    }
    assert!(
        html.contains("useful share") && html.contains("straight"),
        "{html}"
    );
    chromium_loads_every_image(&page, srcs.len());

    // Bad requests name what is wrong.
    assert!(fails(&root, &["--manifest", "nope"]).contains("no retrieval run \"nope\""));
    assert!(fails(&root, &["--manifest", "pr", "--target-share", "0"]).contains("--target-share 0"));
    assert!(fails(&root, &["--manifest", "pr", "--flow-side", "12"]).contains("flow"));
    let out = run(&["eval-policy", "--root", r, "--policy", "missing"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("no trained policy \"missing\""));
}

/// Opens the report in headless Chromium (Debian's `chromium`, installed by `.ci/run`) and
/// checks that the page's load handler marked every image as decoded. Skipped when no
/// Chromium is installed, unless `FLOWRET_REQUIRE_CHROMIUM` is set.
fn chromium_loads_every_image(page: &Path, images: usize) {
    let browser = std::env::var("FLOWRET_CHROMIUM").ok().or_else(|| {
        ["chromium", "chromium-browser", "google-chrome"]
            .into_iter()
            .find(|b| {
                std::process::Command::new(b)
                    .arg("--version")
                    .output()
                    .is_ok_and(|o| o.status.success())
            })
            .map(str::to_string)
    });
    let Some(browser) = browser else {
        assert!(
            std::env::var_os("FLOWRET_REQUIRE_CHROMIUM").is_none(),
            "FLOWRET_REQUIRE_CHROMIUM is set but no chromium is installed"
        );
        eprintln!("skipping the Chromium check: no chromium installed");
        return;
    };
    let profile = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--allow-file-access-from-files",
            "--virtual-time-budget=10000",
            &format!("--user-data-dir={}", profile.path().display()),
            "--dump-dom",
            &format!("file://{}", page.canonicalize().unwrap().display()),
        ])
        .output()
        .unwrap();
    let dom = String::from_utf8_lossy(&out.stdout);
    assert!(
        dom.contains(&format!("data-images=\"{images}\"")),
        "chromium did not run the page's load handler:\n{dom}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(dom.matches("data-loaded=\"yes\"").count(), images, "{dom}");
    assert!(!dom.contains("data-loaded=\"no\""), "{dom}");
}
