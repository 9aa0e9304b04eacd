//! Peg world, the embedded demo data: `flowret demo-data` then `flowret ingest` gives the
//! paper's composition with ground-truth labels, deterministically in the seed; DuckDB reads
//! it; the contact sheet shows the three groups; `flowret demo` runs and resumes.

mod common;

use std::path::Path;

use common::*;

fn demo_data(out: &Path, scale: &str, seed: &str) -> serde_json::Value {
    let o = run_ok(&[
        "demo-data",
        "--out",
        out.to_str().unwrap(),
        "--scale",
        scale,
        "--seed",
        seed,
    ]);
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn full_scale_ingests_to_410_labelled_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    let r = demo_data(&src, "full", "0");
    assert_eq!(r["episodes"], 410);
    let root = tmp.path().join("root");
    ingest_json(&root, "target", &[], &[&src.join("peg_world_target/1.0.0")]);
    let prior = ingest_json(&root, "prior", &[], &[&src.join("peg_world_prior/1.0.0")]);
    assert_eq!(prior["units_run"], 8, "one unit per prior shard");
    assert_eq!(
        sql_csv(&root, "SELECT dataset, \"episode_metadata/role\" AS role, \"episode_metadata/background\" AS bg, \"episode_metadata/target_peg\" AS peg, count(*) AS n, sum(CAST(\"episode_metadata/success\" AS INT)) AS ok FROM episodes GROUP BY 1, 2, 3, 4 ORDER BY 1, 2"),
        "dataset,role,bg,peg,n,ok\nprior,adversarial,A,round,200,0\nprior,useful,B,square,200,200\ntarget,target,A,square,10,10\n"
    );
    // Every frame is labelled with its role and one of the four phases, and every episode
    // passes through all four in order.
    assert_eq!(sql_csv(&root, "SELECT count(*) AS n FROM frames WHERE \"steps/label_phase\" NOT IN ('approach', 'grasp', 'transport', 'place') OR \"steps/label_role\" IS NULL"), "n\n0\n");
    assert_eq!(
        sql_csv(&root, "SELECT count(*) AS n FROM (SELECT episode_id FROM frames GROUP BY dataset, episode_id HAVING count(DISTINCT \"steps/label_phase\") = 4)"),
        "n\n410\n"
    );
    // The nut moves only while grasped: between consecutive steps of an episode with the
    // gripper open on both, the nut stays put.
    assert_eq!(
        sql_csv(&root, "SELECT count(*) AS n FROM frames a JOIN frames b ON a.dataset = b.dataset AND a.episode_id = b.episode_id AND b.step = a.step + 1 \
                    WHERE a.state[4] = 0 AND b.state[4] = 0 AND (a.state[5] <> b.state[5] OR a.state[6] <> b.state[6])"),
        "n\n0\n"
    );
    if let Some(py) = python_with_readers() {
        let script = "import sys, duckdb\nr = sys.argv[1]\nprint(duckdb.sql(f\"SELECT count(DISTINCT episode_id) FROM read_parquet('{r}/frames/*/*.parquet', hive_partitioning=true)\").fetchall()[0][0])";
        let out = std::process::Command::new(py)
            .args(["-c", script, root.to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(
            String::from_utf8_lossy(&out.stdout).trim(),
            "410",
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let sheet = image::open(src.join("contact_sheet.png")).unwrap();
    assert_eq!(
        (sheet.width(), sheet.height()),
        (6 * 128, 3 * 128),
        "one row per role, six frames each"
    );
}

#[test]
fn same_seed_same_bytes_other_seed_other_data() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    demo_data(&a, "small", "5");
    demo_data(&b, "small", "5");
    demo_data(&c, "small", "6");
    let files = |d: &Path| -> Vec<(String, String)> {
        flowret::store::local_files(d)
            .into_iter()
            .filter(|p| p.to_string_lossy().contains(".tfrecord-"))
            .map(|p| {
                (
                    p.strip_prefix(d).unwrap().display().to_string(),
                    sha256(&std::fs::read(&p).unwrap()),
                )
            })
            .collect()
    };
    assert_eq!(files(&a), files(&b));
    assert_ne!(files(&a), files(&c));
}

#[test]
fn demo_runs_resumes_after_a_kill_in_policy_training_and_a_second_run_does_no_work() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("demo");
    // Killed (SIGKILL) once the first policy (BC) has written a checkpoint, then run again:
    // the rest of this test reads the resumed run.
    let demo: Vec<String> = ["demo", "--root", root.to_str().unwrap()]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let runs = root.join("policies/_runs");
    kill_once(&demo, std::time::Duration::from_secs(1800), || {
        has_checkpoint(&runs)
    });
    assert!(!root.join("policies/BC/policy.safetensors").exists());
    let first =
        String::from_utf8(run_ok(&["demo", "--root", root.to_str().unwrap()]).stdout).unwrap();
    assert!(first.contains("| peg_prior  | adversarial | 40"), "{first}");
    // The motion VAE reconstructs held-out episodes' flows well below the mean-field baseline.
    let latest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("models/latest.json")).unwrap()).unwrap();
    let id = latest["model_id"].as_str().unwrap();
    let info: serde_json::Value = serde_json::from_slice(
        &std::fs::read(root.join(format!("models/{id}/model.json"))).unwrap(),
    )
    .unwrap();
    let (val, base) = (
        info["val_mse_px2"].as_f64().unwrap(),
        info["baseline_mse_px2"].as_f64().unwrap(),
    );
    assert!(
        val < 0.7 * base,
        "validation MSE {val} against the baseline's {base}"
    );
    assert!(
        first.contains(&format!("embed {id}/peg_prior,peg_target: 5 units")),
        "{first}"
    );
    // Both retrievals ran; each kept exactly ceil(0.35 * N) prior frames, and after the grasp
    // FlowRetrieval's frames come mostly from the useful demos (same motion, other look).
    for run in ["flow-top-delta-peg_target", "proprio-top-delta-peg_target"] {
        let s: serde_json::Value = serde_json::from_slice(
            &std::fs::read(root.join(format!("retrievals/{run}/summary.json"))).unwrap(),
        )
        .unwrap();
        let n = s["n_prior"].as_u64().unwrap();
        assert_eq!(
            s["retrieved"].as_u64().unwrap(),
            (35 * n).div_ceil(100),
            "{run}"
        );
    }
    let share = sql_csv(
        &root,
        "SELECT avg(CASE WHEN f.\"steps/label_role\" = 'useful' THEN 1.0 ELSE 0.0 END) AS s \
         FROM manifest m JOIN frames f USING (dataset, split, episode_id, step) \
         WHERE m.run = 'flow-top-delta-peg_target' AND m.role = 'retrieved' \
         AND f.\"steps/label_phase\" IN ('transport', 'place')",
    );
    let share: f64 = share.lines().nth(1).unwrap().parse().unwrap();
    assert!(share > 0.6, "useful share after the grasp {share}");
    // Behavior Retrieval ran on its own image-action model and kept its score cut.
    let br: serde_json::Value = serde_json::from_slice(
        &std::fs::read(root.join("retrievals/br-peg_target/summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(br["threshold"], 0.85);
    assert_ne!(br["model_id"].as_str(), Some(id));
    let kept = br["retrieved"].as_u64().unwrap();
    assert!(kept > 0 && kept < br["n_prior"].as_u64().unwrap(), "{br}");
    assert!(first.contains("| useful_share |"), "{first}");
    // The five policies trained from their manifests and ran in closed loop; the table and
    // the report close the demo.
    let table = first
        .split("Closed-loop success in peg world")
        .nth(1)
        .unwrap_or_else(|| panic!("no methods table:\n{first}"));
    for method in [
        "BC ",
        "BC-Co",
        "FlowBC",
        "ProprioRetrieval",
        "FlowRetrieval",
    ] {
        assert!(table.contains(method), "{method} missing:\n{table}");
        let eval: serde_json::Value = serde_json::from_slice(
            &std::fs::read(root.join(format!("policies/{}/eval/peg-world.json", method.trim())))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(eval["episodes"], 50);
    }
    // The demo's last line names the page (eval-policy's lines name their JSON reports).
    let page = first
        .lines()
        .filter_map(|l| l.strip_prefix("report: "))
        .next_back()
        .expect("the demo prints the report's path");
    let html = std::fs::read_to_string(page).unwrap();
    assert!(
        html.contains("FlowRetrieval") && html.contains("all-prior"),
        "{html}"
    );
    // The killed policy resumed to the weights of an uninterrupted run with BC's options
    // (pipelines/demo.toml), so its row of the table is the uninterrupted run's.
    let r = root.to_str().unwrap();
    run_ok(&[
        "train-policy",
        "--root",
        r,
        "--manifest",
        "flow-top-delta-peg_target",
        "--name",
        "BC-uninterrupted",
        "--target-share",
        "1",
        "--flow-weight",
        "0",
        "--steps",
        "800",
        "--batch",
        "32",
        "--lr",
        "1e-3",
        "--checkpoint-every",
        "100",
    ]);
    assert_eq!(
        std::fs::read(root.join("policies/BC/policy.safetensors")).unwrap(),
        std::fs::read(root.join("policies/BC-uninterrupted/policy.safetensors")).unwrap(),
        "the demo killed in BC's training resumed to other weights"
    );
    let rate = |policy: &str| -> serde_json::Value {
        let out = run_ok(&["eval-policy", "--root", r, "--policy", policy, "--json"]);
        let e: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        e["success_rate"].clone()
    };
    assert_eq!(rate("BC"), rate("BC-uninterrupted"));
    let second =
        String::from_utf8(run_ok(&["demo", "--root", root.to_str().unwrap()]).stdout).unwrap();
    assert!(
        second.contains("0 run, 0 failed") && !second.contains("peg world:"),
        "{second}"
    );
}

#[test]
fn libero_copy_of_the_target_set_matches_the_rlds_one_pixel_for_pixel() {
    use arrow::array::AsArray;
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    let r = run_ok(&[
        "demo-data",
        "--out",
        src.to_str().unwrap(),
        "--target",
        "3",
        "--useful",
        "1",
        "--adversarial",
        "1",
    ]);
    let r: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let h5 = std::path::PathBuf::from(r["target_libero"].as_str().unwrap());
    let root = tmp.path().join("root");
    let args = [
        "ingest",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        "asis",
        "--format",
        "libero",
        h5.to_str().unwrap(),
    ];
    run_ok(&args);
    let mut flipped = args.to_vec();
    flipped[4] = "flipped";
    flipped.insert(7, "--flip-images");
    run_ok(&flipped);
    ingest_json(&root, "rlds", &[], &[&src.join("peg_world_target/1.0.0")]);
    let pixels = |dataset: &str, column: &str| -> Vec<Vec<u8>> {
        let f = read_table(&root, "frames", dataset);
        let img = f.column_by_name(column).unwrap().as_struct();
        let bytes = img.column_by_name("bytes").unwrap().as_binary::<i32>();
        (0..f.num_rows())
            .map(|i| {
                image::load_from_memory(bytes.value(i))
                    .unwrap()
                    .to_rgb8()
                    .into_raw()
            })
            .collect()
    };
    let rlds = pixels("rlds", "image");
    let upright = pixels("flipped", "agentview_rgb");
    assert_eq!(rlds.len(), upright.len());
    assert!(
        rlds == upright,
        "flipped LIBERO frames equal the RLDS frames"
    );
    assert!(
        pixels("asis", "agentview_rgb") != rlds,
        "stored as-is, LIBERO frames are upside down"
    );
    let q = String::from_utf8(run_ok(&["sql", "--root", root.to_str().unwrap(), "--format", "csv",
        "SELECT a.dataset, count(*) AS n FROM frames a JOIN frames b ON b.dataset = 'rlds' AND a.step = b.step \
         AND split_part(a.episode_id, '#demo_', 2) = split_part(b.episode_id, '#', 2) \
         WHERE a.dataset = 'flipped' AND a.action = b.action AND a.ee_pos = b.ee_pos GROUP BY 1"]).stdout).unwrap();
    assert_eq!(
        q.lines()
            .nth(1)
            .unwrap()
            .split(',')
            .nth(1)
            .unwrap()
            .parse::<usize>()
            .unwrap(),
        rlds.len(),
        "actions and ee_pos agree too: {q}"
    );
}

/// Flow of the peg world's transport phase follows the nut: the mean flow over the nut's
/// pixels is its displacement in the state, and the static table around it stays at zero.
/// `k = 2`: peg world moves up to 5% of the frame a step, so at `k = 8` the 18-pixel nut
/// travels 40 pixels, beyond what DIS (ours or OpenCV's, measured) can follow; at `k = 2` its
/// motion matches what real robots show at `k = 8`.
#[test]
fn transport_flow_follows_the_nut() {
    use arrow::array::AsArray;
    use flowret::sim::world::NUT_HALF;
    const K: u32 = 2;
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    demo_data(&src, "small", "0");
    let root = tmp.path().join("root");
    ingest_json(&root, "target", &[], &[&src.join("peg_world_target/1.0.0")]);
    // The estimator's field pixel by pixel: stored whole and exact.
    run_ok(&[
        "flow",
        "--root",
        root.to_str().unwrap(),
        "--k",
        &K.to_string(),
        "--store-pool",
        "1",
        "--precision",
        "f32",
    ]);
    assert_eq!(
        sql_csv(
            &root,
            "SELECT (SELECT count(*) FROM frames) AS frames, (SELECT count(*) FROM flows) AS flows"
        ),
        "frames,flows\n367,367\n",
        "one flow row per frame"
    );
    let csv = sql_csv(
        &root,
        &format!(
            "SELECT f.episode_id, f.step, f.state[5], f.state[6], f.state[7], n.state[5], n.state[6], \
                    f.state[1], f.state[2], n.state[1], n.state[2] \
             FROM frames f JOIN frames n ON n.episode_id = f.episode_id AND n.step = f.step + {K} \
             WHERE f.\"steps/label_phase\" = 'transport' AND n.\"steps/label_phase\" = 'transport' ORDER BY 1, 2"
        ),
    );
    let flows = read_table(&root, "flows", "target");
    let ids = flows
        .column_by_name("episode_id")
        .unwrap()
        .as_string::<i32>();
    let steps = flows
        .column_by_name("step")
        .unwrap()
        .as_primitive::<arrow::datatypes::UInt32Type>();
    let field = flows.column_by_name("flow").unwrap().as_fixed_size_list();
    let n = 128usize;
    let (mut rel_errors, mut background) = (Vec::new(), Vec::new());
    let (mut cosines, mut ratios) = (Vec::new(), Vec::new());
    for line in csv.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let v: Vec<f32> = c[2..].iter().map(|x| x.parse().unwrap()).collect();
        let (nut, angle, nut_next) = ((v[0], v[1]), v[2], (v[3], v[4]));
        let (grip, grip_next) = ((v[5], v[6]), (v[7], v[8]));
        let row = (0..flows.num_rows())
            .find(|&r| ids.value(r) == c[0] && steps.value(r) == c[1].parse::<u32>().unwrap())
            .expect("a flow row for every frame");
        let uv: Vec<f32> = field
            .value(row)
            .as_primitive::<arrow::datatypes::Float32Type>()
            .values()
            .to_vec();
        let (ca, sa) = (angle.cos(), angle.sin());
        let (mut sum, mut count) = ((0.0f32, 0.0f32), 0.0f32);
        let (mut bg_sum, mut bg_count) = (0.0f32, 0.0f32);
        for py in 0..n {
            for px in 0..n {
                let (x, y) = ((px as f32 + 0.5) / n as f32, (py as f32 + 0.5) / n as f32);
                let (rx, ry) = (x - nut.0, y - nut.1);
                let m = (ca * rx + sa * ry).abs().max((-sa * rx + ca * ry).abs());
                let i = 2 * (py * n + px);
                if m < NUT_HALF && m > NUT_HALF * 0.45 {
                    sum = (sum.0 + uv[i], sum.1 + uv[i + 1]);
                    count += 1.0;
                }
                let far = |p: (f32, f32)| ((x - p.0).powi(2) + (y - p.1).powi(2)).sqrt() > 0.3;
                if far(nut) && far(nut_next) && far(grip) && far(grip_next) {
                    bg_sum += (uv[i] * uv[i] + uv[i + 1] * uv[i + 1]).sqrt();
                    bg_count += 1.0;
                }
            }
        }
        let mean = (sum.0 / count, sum.1 / count);
        let want = (
            (nut_next.0 - nut.0) * n as f32,
            (nut_next.1 - nut.1) * n as f32,
        );
        let norm = (want.0.powi(2) + want.1.powi(2)).sqrt();
        if norm > 1.0 {
            let err = ((mean.0 - want.0).powi(2) + (mean.1 - want.1).powi(2)).sqrt();
            rel_errors.push(err / norm);
            let got = (mean.0.powi(2) + mean.1.powi(2)).sqrt().max(1e-6);
            cosines.push((mean.0 * want.0 + mean.1 * want.1) / (got * norm));
            ratios.push(got / norm);
        }
        if bg_count > 0.0 {
            background.push(bg_sum / bg_count);
        }
    }
    assert!(
        rel_errors.len() >= 20,
        "{} moving transport frames",
        rel_errors.len()
    );
    let median = |v: &mut Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let (err, cos, ratio) = (
        median(&mut rel_errors),
        median(&mut cosines),
        median(&mut ratios),
    );
    let bg = background.iter().sum::<f32>() / background.len() as f32;
    eprintln!(
        "transport over {} frames, medians: direction cosine {cos:.3}, speed ratio {ratio:.3}, \
         relative error {err:.3}; static table {bg:.3} px",
        rel_errors.len()
    );
    // The nut's flow points where the nut goes; DIS underestimates its speed (patches mix the
    // small ring with the static striped table), hence the loose bound on the ratio.
    assert!(cos > 0.9, "median direction cosine {cos}");
    assert!(ratio > 0.3, "median speed ratio {ratio}");
    assert!(bg < 0.25, "static table moves {bg} px on average");

    let png = tmp.path().join("transport.png");
    let (episode, step) = csv
        .lines()
        .nth(1 + rel_errors.len() / 2)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[0].to_string(), c[1].to_string())
        })
        .unwrap();
    run_ok(&[
        "flow-vis",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        "target",
        "--episode-id",
        &episode,
        "--step",
        &step,
        "--out",
        png.to_str().unwrap(),
    ]);
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (4 * 128, 128));
}
