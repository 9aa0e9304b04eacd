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
fn demo_runs_and_a_second_run_does_no_work() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("demo");
    let first =
        String::from_utf8(run_ok(&["demo", "--root", root.to_str().unwrap()]).stdout).unwrap();
    assert!(first.contains("| peg_prior  | adversarial | 40"), "{first}");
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
