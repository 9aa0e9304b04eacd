//! `flowret retrieve --delta auto` on real processes over a real root: the density-ratio rule
//! keeps exactly the prior frames whose kernel density ratio, recomputed in plain SQL term by
//! term, exceeds 1, with the ratio as their weight; the holdout rule's eta is the 90% quantile
//! of the target's held-out distances, recomputed the same way; the summary says how the cut
//! was chosen; a target with one episode is refused by the holdout rule with nothing written;
//! and `train-policy --weighting manifest` prepares each retrieved frame as often as its weight
//! gives it.

mod common;

use std::path::Path;

use common::*;

/// A root with a four-episode target, an eight-episode prior, a one-episode target, a tiny VAE
/// and every embedding.
fn root_with_embeddings(work: &Path) -> std::path::PathBuf {
    common::root_with_embeddings(
        work,
        &[("tgt", 1, 4, 11), ("pri", 2, 4, 12), ("solo", 1, 1, 13)],
    )
}

fn retrieve(root: &Path, target: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "retrieve",
        "--root",
        root.to_str().unwrap(),
        "--target",
        target,
        "--prior",
        "pri",
        "--min-flow",
        "0.5",
        "--delta",
        "auto",
        "--json",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn summary(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    r["summary"].clone()
}

fn scalar(root: &Path, sql: &str) -> String {
    sql_csv(root, sql).lines().nth(1).unwrap_or("").to_string()
}

/// The candidate frames of a dataset, as the built-in SQL filters them.
fn frames(dataset: &str) -> String {
    format!(
        "SELECT episode_id, step, z FROM embeddings WHERE dataset = '{dataset}' AND max_magnitude >= 0.5"
    )
}

#[test]
fn the_density_ratio_rule_keeps_the_frames_whose_ratio_exceeds_one() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let s = summary(&retrieve(&root, "tgt", &["--run", "d"]));
    let n: u64 = scalar(&root, &format!("SELECT count(*) FROM ({})", frames("pri")))
        .parse()
        .unwrap();
    assert_eq!(s["n_prior"], n);
    assert_eq!(s["cut"]["rule"], "density-ratio");
    // The prior is smaller than the reference sample's 4,096: all of it is the reference.
    assert_eq!(s["cut"]["reference_frames"], n as f64);
    let h = s["cut"]["bandwidth"].as_f64().unwrap();
    assert!(h > 0.0, "{s}");
    let retrieved = s["retrieved"].as_u64().unwrap();
    assert!(retrieved > 0 && retrieved < n, "{retrieved} of {n}");
    assert!((s["delta"].as_f64().unwrap() - retrieved as f64 / n as f64).abs() < 1e-12);
    assert_eq!(s["cut"]["delta"], s["delta"]);

    // Term by term in plain SQL: the target's mean kernel value over the prior's, each prior
    // frame left out of its own mean.
    let kernel =
        format!("exp(-power(CAST(l2_distance(a.z, b.z) AS DOUBLE), 2) / (2 * {h:?} * {h:?}))");
    let brute = format!(
        "WITH p AS ({p}), t AS ({t}), \
         pt AS (SELECT a.episode_id, a.step, avg({kernel}) AS d FROM p a CROSS JOIN t b GROUP BY 1, 2), \
         pp AS (SELECT a.episode_id, a.step, avg({kernel}) AS d FROM p a JOIN p b \
                ON NOT (a.episode_id = b.episode_id AND a.step = b.step) GROUP BY 1, 2), \
         ratio AS (SELECT pt.episode_id, pt.step, pt.d / pp.d AS r FROM pt JOIN pp \
                   ON pt.episode_id = pp.episode_id AND pt.step = pp.step) ",
        p = frames("pri"),
        t = frames("tgt"),
    );
    let want: u64 = scalar(
        &root,
        &format!("{brute} SELECT count(*) FROM ratio WHERE r > 1"),
    )
    .parse()
    .unwrap();
    assert_eq!(retrieved, want);
    // The same frames, each weighted by its ratio.
    let joined = format!(
        "{brute} SELECT count(*), max(abs(m.weight - r.r) / r.r) FROM manifest m JOIN ratio r \
         ON m.episode_id = r.episode_id AND m.step = r.step \
         WHERE m.run = 'd' AND m.role = 'retrieved' AND r.r > 1"
    );
    let row = scalar(&root, &joined);
    let (count, err) = row.split_once(',').unwrap();
    assert_eq!(count, want.to_string());
    let err: f64 = err.parse().unwrap();
    assert!(err < 1e-3, "relative weight error {err}");
    // Targets weigh 1; ranks follow distance as top delta's do.
    assert_eq!(
        scalar(
            &root,
            "SELECT count(*) FROM manifest WHERE run = 'd' AND role = 'target' AND weight <> 1"
        ),
        "0"
    );
    assert_eq!(
        scalar(&root, "SELECT min(rank) || '-' || max(rank) FROM manifest WHERE run = 'd' AND role = 'retrieved'"),
        format!("1-{retrieved}")
    );
    assert_eq!(
        scalar(&root, "SELECT cut_rule FROM retrievals WHERE run = 'd'"),
        "density-ratio"
    );
    // A fixed cut weighs every row 1.
    let fixed = run_ok(&[
        "retrieve",
        "--root",
        root.to_str().unwrap(),
        "--target",
        "tgt",
        "--prior",
        "pri",
        "--min-flow",
        "0.5",
        "--delta",
        "0.3",
        "--run",
        "f",
        "--json",
    ]);
    let f: serde_json::Value = serde_json::from_slice(&fixed.stdout).unwrap();
    assert!(f["summary"].get("cut").is_none(), "{f}");
    assert_eq!(
        scalar(
            &root,
            "SELECT count(*) FROM manifest WHERE run = 'f' AND weight <> 1"
        ),
        "0"
    );

    // Weighted sampling: every retrieved frame prepared as often as systematic resampling of
    // its weight gives it (in key order, frame i gets floor(C_i + 1/2) - floor(C_(i-1) + 1/2)
    // copies, C the running weight scaled to total the retrieved rows), recomputed here.
    let rows = sql_csv(
        &root,
        "SELECT episode_id, step, weight FROM manifest WHERE run = 'd' AND role = 'retrieved' \
         ORDER BY dataset, split, episode_id, step",
    );
    let rows: Vec<(String, u32, f64)> = rows
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].to_string(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
            )
        })
        .collect();
    let total: f64 = rows.iter().map(|r| r.2).sum();
    let mut want = std::collections::BTreeMap::new();
    let (mut running, mut before) = (0f64, 0f64);
    for (ep, step, w) in &rows {
        running += w;
        let at = (running / total * rows.len() as f64 + 0.5).floor();
        if at > before {
            want.insert((ep.clone(), *step), (at - before) as usize);
        }
        before = at;
    }
    assert_eq!(want.values().sum::<usize>(), rows.len());
    let uniform: std::collections::BTreeMap<(String, u32), usize> =
        rows.iter().map(|(e, s, _)| ((e.clone(), *s), 1)).collect();
    for (name, weighting) in [("uniform", "uniform"), ("weighted", "manifest")] {
        let args = [
            "train-policy",
            "--root",
            root.to_str().unwrap(),
            "--manifest",
            "d",
            "--name",
            name,
            "--steps",
            "1",
            "--batch",
            "4",
            "--image-side",
            "32",
            "--channels",
            "8,16",
            "--flow-side",
            "16",
            "--hidden",
            "32",
            "--weighting",
            weighting,
            "--json",
        ];
        run_ok(&args);
    }
    let mut seen = Vec::new();
    for id in std::fs::read_dir(root.join("policy_samples")).unwrap() {
        let dir = id.unwrap().path().join("role=retrieved");
        let mut counts = std::collections::BTreeMap::new();
        for f in parquet_files(&dir) {
            let b = read_parquet(&f);
            let (ep, step) = (
                b.column_by_name("episode_id").unwrap(),
                b.column_by_name("step").unwrap(),
            );
            for i in 0..b.num_rows() {
                let e = match &values(ep, i)[..] {
                    [Val::S(e)] => e.clone(),
                    v => panic!("{v:?}"),
                };
                let s = match &values(step, i)[..] {
                    [Val::I(s)] => *s as u32,
                    v => panic!("{v:?}"),
                };
                *counts.entry((e, s)).or_insert(0usize) += 1;
            }
        }
        seen.push(counts);
    }
    assert_eq!(seen.len(), 2, "one samples folder per weighting");
    assert!(
        seen.contains(&uniform) && seen.contains(&want),
        "{seen:?} vs {want:?}"
    );
    assert_ne!(uniform, want, "the weights are not all equal");
}

#[test]
fn the_holdout_rule_cuts_where_the_targets_held_out_frames_fall() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let s = summary(&retrieve(
        &root,
        "tgt",
        &["--auto-rule", "holdout", "--run", "h"],
    ));
    assert_eq!(s["cut"]["rule"], "holdout");
    assert_eq!(s["cut"]["recall"], 0.9);
    // Each target frame's distance to the nearest frame of another target episode.
    let held: Vec<f64> = sql_csv(
        &root,
        &format!(
            "WITH t AS ({t}) SELECT min(l2_distance(a.z, b.z)) AS d FROM t a JOIN t b \
             ON a.episode_id <> b.episode_id GROUP BY a.episode_id, a.step ORDER BY d",
            t = frames("tgt")
        ),
    )
    .lines()
    .skip(1)
    .map(|l| l.parse().unwrap())
    .collect();
    assert!(held.len() > 10, "{}", held.len());
    assert_eq!(s["cut"]["held_out_frames"], held.len() as f64);
    let k = (held.len() * 9).div_ceil(10);
    let eta = held[k - 1];
    let got = s["cut"]["eta"].as_f64().unwrap();
    assert!((got - eta).abs() <= 1e-6 * eta.max(1.0), "{got} vs {eta}");
    // Every prior frame at or under eta, nothing else.
    let within: u64 = scalar(
        &root,
        &format!(
            "WITH p AS ({p}), t AS ({t}), d AS (SELECT a.episode_id, a.step, min(l2_distance(a.z, b.z)) AS d \
             FROM p a CROSS JOIN t b GROUP BY 1, 2) SELECT count(*) FROM d WHERE d <= {got:?}",
            p = frames("pri"),
            t = frames("tgt")
        ),
    )
    .parse()
    .unwrap();
    assert_eq!(s["retrieved"], within);

    // One target episode: nothing is held out, the rule refuses, and no manifest is written.
    let out = retrieve(
        &root,
        "solo",
        &[
            "--auto-rule",
            "holdout",
            "--run",
            "solo-h",
            "--on-error",
            "fail",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("at least two episodes"),
        "{err}"
    );
    assert!(!root.join("retrievals/solo-h/manifest.parquet").exists());
    // --delta auto is a top-delta rule of FlowRetrieval.
    let out = retrieve(&root, "tgt", &["--method", "proprio"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--delta auto"),
        "{err}"
    );
}
