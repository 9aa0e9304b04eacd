//! `flowret retrieve` on real processes over a real root (synthetic RLDS ingested, flows, a tiny
//! VAE trained, embeddings): the top-delta cut is exactly ceil(delta * N) and agrees with a
//! brute-force SQL computation, k-NN agrees with brute force, re-runs are no-ops, DuckDB reads
//! the manifest, bad requests name what is wrong and write nothing.

mod common;

use std::path::Path;

use common::*;

/// A root with a target and a prior dataset, a tiny VAE and every embedding.
fn root_with_embeddings(work: &Path) -> std::path::PathBuf {
    common::root_with_embeddings(work, &[("tgt", 1, 4, 11), ("pri", 2, 4, 12)])
}

fn retrieve(root: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "retrieve",
        "--root",
        root.to_str().unwrap(),
        "--target",
        "tgt",
        "--prior",
        "pri",
        "--json",
    ];
    args.extend_from_slice(extra);
    serde_json::from_slice(&run_ok(&args).stdout).expect("retrieve --json prints JSON")
}

/// Runs a `tgt` from `pri` retrieval that must fail; returns its stderr.
fn retrieve_fails(root: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "retrieve",
        "--root",
        root.to_str().unwrap(),
        "--target",
        "tgt",
        "--prior",
        "pri",
    ];
    args.extend_from_slice(extra);
    let out = run(&args);
    assert!(!out.status.success(), "{args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn scalar(root: &Path, sql: &str) -> String {
    let csv = sql_csv(root, sql);
    csv.lines().nth(1).unwrap_or("").to_string()
}

#[test]
fn top_delta_keeps_exactly_ceil_delta_n_nearest_frames_and_reruns_are_no_ops() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let r = retrieve(
        &root,
        &["--delta", "0.3", "--min-flow", "0.5", "--run", "t"],
    );
    assert_eq!(r["run"]["units_run"], 1);
    let s = &r["summary"];
    let n: u64 = scalar(
        &root,
        "SELECT count(*) FROM embeddings WHERE dataset = 'pri' AND max_magnitude >= 0.5",
    )
    .parse()
    .unwrap();
    let n_target: u64 = scalar(
        &root,
        "SELECT count(*) FROM embeddings WHERE dataset = 'tgt' AND max_magnitude >= 0.5",
    )
    .parse()
    .unwrap();
    assert!(n > 20 && n_target > 5, "{n} {n_target}");
    let want = (3 * n).div_ceil(10);
    assert_eq!(s["n_prior"], n);
    assert_eq!(s["retrieved"], want, "ceil(0.3 * {n})");
    assert_eq!(s["n_target"], n_target);
    assert_eq!(
        scalar(
            &root,
            "SELECT count(*) FROM manifest WHERE run = 't' AND role = 'retrieved'"
        ),
        want.to_string()
    );
    assert_eq!(
        scalar(
            &root,
            "SELECT count(*) FROM manifest WHERE run = 't' AND role = 'target'"
        ),
        n_target.to_string()
    );
    // Brute force in plain SQL (l2_distance over every pair): the manifest's distances are the
    // true nearest-target distances, and no frame left out is nearer than the last one kept.
    let brute = "WITH d AS (SELECT p.episode_id, p.step, min(l2_distance(p.z, t.z)) AS dmin \
        FROM embeddings p CROSS JOIN embeddings t \
        WHERE p.dataset = 'pri' AND p.max_magnitude >= 0.5 AND t.dataset = 'tgt' AND t.max_magnitude >= 0.5 \
        GROUP BY 1, 2) ";
    let err: f64 = scalar(
        &root,
        &format!(
            "{brute} SELECT max(abs(m.distance - d.dmin) / greatest(d.dmin, 1e-6)) FROM manifest m \
             JOIN d ON m.episode_id = d.episode_id AND m.step = d.step WHERE m.role = 'retrieved'"
        ),
    )
    .parse()
    .unwrap();
    assert!(err < 1e-5, "relative distance error {err}");
    let nearer_left_out = scalar(
        &root,
        &format!(
            "{brute} SELECT count(*) FROM d LEFT JOIN (SELECT * FROM manifest WHERE role = 'retrieved') m \
             ON m.episode_id = d.episode_id AND m.step = d.step \
             WHERE m.step IS NULL AND d.dmin < (SELECT eta FROM retrievals WHERE run = 't')"
        ),
    );
    assert_eq!(nearer_left_out, "0");
    // Ranks are 1..K in distance order; windows stay inside their episodes.
    assert_eq!(
        scalar(
            &root,
            "SELECT count(*) FROM manifest WHERE role = 'retrieved' AND (window_end >= episode_len OR window_end < step)"
        ),
        "0"
    );
    assert_eq!(
        scalar(
            &root,
            "SELECT min(rank) || '-' || max(rank) FROM manifest WHERE role = 'retrieved'"
        ),
        format!("1-{want}")
    );
    let again = retrieve(
        &root,
        &["--delta", "0.3", "--min-flow", "0.5", "--run", "t"],
    );
    assert_eq!(again["run"]["units_run"], 0);
    assert_eq!(again["run"]["units_skipped"], 1);
    // Another delta under the same run name redoes the run.
    let other = retrieve(
        &root,
        &["--delta", "0.5", "--min-flow", "0.5", "--run", "t"],
    );
    assert_eq!(other["run"]["units_run"], 1);
    assert_eq!(other["summary"]["retrieved"], n.div_ceil(2));

    // The built-in file copied elsewhere runs as it is (its parts are the built-in ones) and
    // gives the same manifest; a part of the same name beside the copy replaces the built-in
    // one: here a cut that keeps the nearest half whatever --delta says.
    let mine = tmp.path().join("mine");
    std::fs::create_dir_all(mine.join("parts")).unwrap();
    let copy = mine.join("retrieve_flow.sql");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/retrieve_flow.sql"),
        &copy,
    )
    .unwrap();
    let copy_arg = copy.to_str().unwrap();
    let copied = retrieve(
        &root,
        &[
            "--delta",
            "0.5",
            "--min-flow",
            "0.5",
            "--run",
            "copied",
            "--sql",
            copy_arg,
        ],
    );
    assert_eq!(copied["summary"]["retrieved"], n.div_ceil(2));
    let rows = |run: &str| {
        scalar(
            &root,
            &format!(
                "SELECT string_agg(episode_id || ':' || step || ':' || coalesce(rank, 0), ',' \
                 ORDER BY role, rank, episode_id, step) FROM manifest WHERE run = '{run}'"
            ),
        )
    };
    assert_eq!(rows("copied"), rows("t"));
    let cut = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/parts/cut_top_delta.sql"),
    )
    .unwrap()
    .replace("{{delta_ppm}}", "500000");
    std::fs::write(mine.join("parts/cut_top_delta.sql"), cut).unwrap();
    let edited = retrieve(
        &root,
        &[
            "--delta",
            "0.1",
            "--min-flow",
            "0.5",
            "--run",
            "edited",
            "--sql",
            copy_arg,
        ],
    );
    assert_eq!(edited["summary"]["retrieved"], n.div_ceil(2));
    assert_eq!(rows("edited"), rows("t"));
    // The summary records the text as run: the parts spliced in, no directive left.
    let sql = edited["summary"]["sql"].as_str().unwrap();
    assert!(
        sql.contains("* 500000 + 999999") && !sql.contains("\n{{include"),
        "{sql}"
    );

    if let Some(py) = python_with_readers() {
        let path = root.join("retrievals/t/manifest.parquet");
        let out = std::process::Command::new(py)
            .args([
                "-c",
                "import duckdb, sys; print(duckdb.sql(f\"SELECT count(*) FILTER (WHERE role = 'retrieved'), min(rank), max(distance) IS NOT NULL FROM read_parquet('{sys.argv[1]}')\").fetchall()[0])",
                path.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(
            String::from_utf8_lossy(&out.stdout).trim(),
            format!("({}, 1, True)", n.div_ceil(2))
        );
    }
}

#[test]
fn knn_retrieves_every_target_frames_nearest_prior_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let r = retrieve(
        &root,
        &[
            "--strategy",
            "knn",
            "--k",
            "3",
            "--min-flow",
            "0",
            "--run",
            "nn",
        ],
    );
    let n_target: u64 = scalar(
        &root,
        "SELECT count(*) FROM embeddings WHERE dataset = 'tgt'",
    )
    .parse()
    .unwrap();
    let retrieved = r["summary"]["retrieved"].as_u64().unwrap();
    assert!(retrieved >= 3 && retrieved <= 3 * n_target, "{retrieved}");
    // Brute force over every pair: a prior frame strictly nearer a target frame than that
    // target's 3rd nearest is in the manifest (a tiny VAE maps many frames to equal vectors, so
    // which of equally near frames fills the last places is a tie-break).
    let pairs = "WITH pairs AS (SELECT t.episode_id AS te, t.step AS ts, p.episode_id AS pe, p.step AS ps, \
           l2_distance(p.z, t.z) AS d, \
           row_number() OVER (PARTITION BY t.episode_id, t.step ORDER BY l2_distance(p.z, t.z), p.episode_id, p.step) AS r \
           FROM embeddings t CROSS JOIN embeddings p WHERE t.dataset = 'tgt' AND p.dataset = 'pri'), \
         kth AS (SELECT te, ts, d AS dk FROM pairs WHERE r = 3) ";
    let missing = scalar(
        &root,
        &format!(
            "{pairs} SELECT count(*) FROM pairs JOIN kth USING (te, ts) \
             LEFT JOIN (SELECT * FROM manifest WHERE run = 'nn' AND role = 'retrieved') m \
             ON m.episode_id = pairs.pe AND m.step = pairs.ps \
             WHERE pairs.d < kth.dk - 1e-5 AND m.step IS NULL"
        ),
    );
    assert_eq!(missing, "0");
    // The knn table function's distances per (target, rank) are the brute-force ones.
    let err: f64 = scalar(
        &root,
        &format!(
            "{pairs}, k AS (SELECT target_episode_id AS te, target_step AS ts, rank AS r, distance FROM \
             knn('SELECT episode_id, step, z FROM embeddings WHERE dataset = ''pri''', \
                 'SELECT episode_id, step, z FROM embeddings WHERE dataset = ''tgt''', 3)) \
             SELECT max(abs(k.distance - pairs.d)) FROM k JOIN pairs USING (te, ts, r)"
        ),
    )
    .parse()
    .unwrap();
    assert!(err < 1e-4, "{err}");
    // Run twice, the manifest is byte-identical (ties broken by the frame key, not scan order).
    let first = std::fs::read(root.join("retrievals/nn/manifest.parquet")).unwrap();
    std::fs::remove_dir_all(root.join("retrievals/nn")).unwrap();
    std::fs::remove_dir_all(root.join("_jobs/retrieve")).unwrap();
    retrieve(
        &root,
        &[
            "--strategy",
            "knn",
            "--k",
            "3",
            "--min-flow",
            "0",
            "--run",
            "nn",
            "--threads",
            "1",
        ],
    );
    assert_eq!(
        first,
        std::fs::read(root.join("retrievals/nn/manifest.parquet")).unwrap()
    );
    // And the knn table function on its own, as a user would call it.
    let rows = scalar(
        &root,
        "SELECT count(*) FROM knn('SELECT episode_id, step, z FROM embeddings WHERE dataset = ''pri''', \
         'SELECT episode_id, step, z FROM embeddings WHERE dataset = ''tgt''', 3)",
    );
    assert_eq!(rows, (3 * n_target).to_string());
}

#[test]
fn bad_requests_name_what_is_wrong_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let r = root.to_str().unwrap();
    let fails = |args: &[&str], want: &str| {
        let out = run(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(want),
            "{args:?}: {err}"
        );
    };
    // The dataset names apart, every case runs `retrieve --target tgt --prior pri`.
    let refused = |extra: &[&str], want: &str| {
        let err = retrieve_fails(&root, extra);
        assert!(err.contains(want), "{extra:?}: {err}");
    };
    refused(&["--delta", "0"], "--delta 0");
    fails(
        &[
            "retrieve", "--root", r, "--target", "nope", "--prior", "pri",
        ],
        "no data for target dataset nope",
    );
    fails(
        &["retrieve", "--root", r, "--target", "tgt", "--prior", "tgt"],
        "both the target and a prior",
    );
    fails(
        &[
            "retrieve", "--root", r, "--target", "tgt", "--prior", "typo",
        ],
        "no data for prior dataset typo",
    );
    // One flag, several values: the second is a prior of its own, not a stray argument.
    fails(
        &[
            "retrieve", "--root", r, "--target", "tgt", "--prior", "pri", "typo",
        ],
        "no data for prior dataset typo",
    );
    // A mistyped root is named as missing, and not made.
    let missing = tmp.path().join("no-such-root");
    fails(
        &[
            "retrieve",
            "--root",
            missing.to_str().unwrap(),
            "--target",
            "tgt",
            "--prior",
            "pri",
        ],
        "no-such-root: no such folder",
    );
    assert!(!missing.exists(), "retrieve made the missing root");
    refused(&["--model", "feedbeef"], "feedbeef");
    let sql = tmp.path().join("mine.sql");
    let sql_arg = sql.to_str().unwrap();
    std::fs::write(&sql, "SELECT {{nope}}").unwrap();
    refused(&["--sql", sql_arg], "mine.sql: parameter {{nope}}");
    std::fs::write(
        &sql,
        "SELECT 'target' AS role, dataset, split, episode_id FROM frames",
    )
    .unwrap();
    refused(
        &["--sql", sql_arg, "--on-error", "fail", "--run", "bad"],
        "no column \"step\"",
    );
    assert!(
        !root.join("retrievals/bad").exists()
            || std::fs::read_dir(root.join("retrievals/bad"))
                .unwrap()
                .next()
                .is_none()
    );
    // Frames whose episodes are gone from `episodes` (one of its files deleted): with every
    // prior frame kept, some are among them, and the run fails naming one instead of
    // writing a manifest without them.
    let episodes = root.join("episodes/dataset=pri");
    let first = std::fs::read_dir(&episodes)
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    std::fs::remove_file(&first).unwrap();
    refused(
        &["--delta", "1", "--on-error", "fail", "--run", "orphans"],
        "no episode in the root's `episodes` table holds this frame",
    );
    assert!(!root.join("retrievals/orphans/manifest.parquet").exists());
}

#[test]
fn behavior_retrieval_keeps_the_prior_frames_above_the_normalised_score_cut() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let r = root.to_str().unwrap();
    let flow_model = retrieve(&root, &[])["summary"]["model_id"].clone();
    // Without an image-action model, br says what to train; a cut outside [0, 1] is refused.
    let msg = retrieve_fails(&root, &["--method", "br"]);
    assert!(msg.contains("train-vae --input image-action"), "{msg}");
    let msg = retrieve_fails(&root, &["--method", "br", "--threshold", "1.5"]);
    assert!(msg.contains("--threshold 1.5"), "{msg}");
    // Behavior Retrieval's VAE over (picture, action) pairs of the frames table.
    let mut train = vec![
        "train-vae",
        "--root",
        r,
        "--input",
        "image-action",
        "--image-side",
        "16",
        "--steps",
        "20",
        "--json",
    ];
    train.extend(TINY_VAE.iter().filter(|a| !["--pool", "2"].contains(a)));
    let trained: serde_json::Value = serde_json::from_slice(&run_ok(&train).stdout).unwrap();
    let model = trained["model"]["model_id"].as_str().unwrap().to_string();
    assert_eq!(trained["model"]["config"]["input"]["kind"], "image-action");
    let embedded: serde_json::Value = serde_json::from_slice(
        &run_ok(&["embed", "--root", r, "--input", "image-action", "--json"]).stdout,
    )
    .unwrap();
    let frames: u64 = scalar(&root, "SELECT count(*) FROM frames")
        .parse()
        .unwrap();
    assert_eq!(embedded["rows_written"], frames, "one embedding per frame");
    // Frames have no flow: NULL flow columns, the camera the flows are of (the primary one).
    let camera = scalar(&root, "SELECT DISTINCT camera FROM flows");
    assert_eq!(
        scalar(
            &root,
            &format!("SELECT count(*) FROM embeddings WHERE model = '{model}' AND k_effective IS NULL AND camera = '{camera}'")
        ),
        frames.to_string()
    );
    // The flow model stays the default of flow retrieval and embedding.
    let again = retrieve(&root, &["--run", "flow-again"]);
    assert_eq!(again["summary"]["model_id"], flow_model);
    let out = retrieve(
        &root,
        &["--method", "br", "--threshold", "0.6", "--run", "br"],
    );
    let s = &out["summary"];
    assert_eq!(s["model_id"], model.as_str());
    assert_eq!(s["threshold"], 0.6);
    assert_eq!(
        scalar(&root, "SELECT threshold FROM retrievals WHERE run = 'br'"),
        "0.6"
    );
    assert_eq!(
        s["n_prior"],
        scalar(&root, "SELECT count(*) FROM frames WHERE dataset = 'pri'")
            .parse::<u64>()
            .unwrap()
    );
    // Brute force: concat(mu, action), every pair's distance, the prior's min-max bounds.
    let brute = format!(
        "WITH f AS (SELECT e.dataset, e.episode_id, e.step, vector_concat(e.z, fr.action) AS x \
         FROM embeddings e JOIN frames fr ON fr.dataset = e.dataset AND fr.episode_id = e.episode_id AND fr.step = e.step \
         WHERE e.model = '{model}'), \
         d AS (SELECT p.episode_id, p.step, min(l2_distance(p.x, t.x)) AS dmin FROM f p CROSS JOIN f t \
         WHERE p.dataset = 'pri' AND t.dataset = 'tgt' GROUP BY 1, 2), \
         b AS (SELECT min(dmin) AS lo, max(dmin) AS hi FROM d) "
    );
    let want: u64 = scalar(
        &root,
        &format!("{brute} SELECT count(*) FROM d, b WHERE (hi - dmin) / (hi - lo) >= 0.6"),
    )
    .parse()
    .unwrap();
    assert!(want > 0 && want < s["n_prior"].as_u64().unwrap(), "{want}");
    assert_eq!(s["retrieved"], want);
    let err: f64 = scalar(
        &root,
        &format!(
            "{brute} SELECT max(abs(m.distance - d.dmin) / greatest(d.dmin, 1e-6)) FROM manifest m \
             JOIN d ON m.episode_id = d.episode_id AND m.step = d.step WHERE m.run = 'br' AND m.role = 'retrieved'"
        ),
    )
    .parse()
    .unwrap();
    assert!(err < 1e-5, "relative distance error {err}");
    assert_eq!(
        scalar(&root, "SELECT count(DISTINCT method) || method FROM manifest WHERE run = 'br' GROUP BY method"),
        "1br"
    );
    // A flow model is not an image-action model.
    let flow_id = flow_model.as_str().unwrap();
    let msg = retrieve_fails(&root, &["--method", "br", "--model", flow_id]);
    assert!(
        msg.contains(flow_id) && msg.contains("image-action"),
        "{msg}"
    );
}

/// The whole-ranking formulation the pipeline replaced (every prior frame sorted, the cut from
/// a count window): the oracle for the threshold-first pipeline.
const RANK_EVERY_FRAME_SQL: &str = "
CREATE VIEW target_frames AS SELECT dataset, split, episode_id, step, k_effective, z FROM embeddings
WHERE model = {{model}} AND dataset = {{target}} AND max_magnitude >= CAST({{min_flow}} AS REAL);
CREATE VIEW prior_frames AS SELECT dataset, split, episode_id, step, k_effective, z FROM embeddings
WHERE model = {{model}} AND dataset IN ({{priors}}) AND max_magnitude >= CAST({{min_flow}} AS REAL);
WITH
scored AS (
  SELECT dataset, split, episode_id, step, k_effective,
         nearest_l2_match(z, (SELECT array_agg(z ORDER BY dataset, split, episode_id, step)
                              FROM target_frames)) AS m
  FROM prior_frames),
ranked AS (
  SELECT *, row_number() OVER (ORDER BY m['distance'], dataset, split, episode_id, step) AS rank,
         count(*) OVER () AS n
  FROM scored),
target_keys AS (
  SELECT episode_id, step,
         CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1 AS target_index
  FROM target_frames),
retrieved AS (
  SELECT r.*, t.episode_id AS target_episode_id, t.step AS target_step
  FROM ranked r JOIN target_keys t ON r.m['target'] = t.target_index
  WHERE CAST(r.rank AS BIGINT) * 1000000 <= r.n * {{delta_ppm}} + 999999),
rows AS (
  SELECT 'retrieved' AS role, dataset, split, episode_id, step, k_effective,
         m['distance'] AS distance, rank, target_episode_id, target_step, n
  FROM retrieved
  UNION ALL
  SELECT 'target', dataset, split, episode_id, step, k_effective, NULL, NULL, NULL, NULL, NULL
  FROM target_frames)
SELECT {{run}} AS run, {{method}} AS method, x.role, x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, f.episode_len, x.distance, x.rank,
       x.target_episode_id, x.target_step, x.n AS n_prior
FROM rows x JOIN frames f
  ON f.dataset = x.dataset AND f.split = x.split AND f.episode_id = x.episode_id AND f.step = x.step
ORDER BY x.role DESC, x.rank, x.dataset, x.split, x.episode_id, x.step;
";

/// Copies `from`'s files to `to` (one level of partition folders).
fn copy_partition(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn ties_at_the_threshold_are_cut_by_the_frame_key_as_a_full_ranking_cuts_them() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    // A twin of the prior dataset: every episode, frame and vector again under the dataset
    // `pri2`, so every distance is tied with its twin's, the one at the cut included.
    for table in ["frames", "episodes"] {
        copy_partition(
            &root.join(format!("{table}/dataset=pri")),
            &root.join(format!("{table}/dataset=pri2")),
        );
    }
    let model_dir = std::fs::read_dir(root.join("embeddings"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    copy_partition(
        &model_dir.join("dataset=pri"),
        &model_dir.join("dataset=pri2"),
    );
    let n: u64 = scalar(
        &root,
        "SELECT count(*) FROM embeddings WHERE dataset IN ('pri', 'pri2')",
    )
    .parse()
    .unwrap();
    // An odd cut splits a twin pair: delta (in thousandths) chosen so ceil(delta * N) is odd.
    let (delta, kept) = (300..1000u64)
        .map(|milli| (milli, (milli * n).div_ceil(1000)))
        .find(|&(_, kept)| kept % 2 == 1)
        .unwrap();
    let delta = format!("{}", delta as f64 / 1000.0);
    let oracle = tmp.path().join("rank_every_frame.sql");
    std::fs::write(&oracle, RANK_EVERY_FRAME_SQL).unwrap();
    for (run, sql) in [("piped", None), ("oracle", Some(&oracle))] {
        let mut extra = vec![
            "--prior",
            "pri2",
            "--delta",
            &delta,
            "--min-flow",
            "0",
            "--run",
            run,
        ];
        if let Some(f) = sql {
            extra.extend_from_slice(&["--sql", f.to_str().unwrap()]);
        }
        let r = retrieve(&root, &extra);
        assert_eq!(r["summary"]["n_prior"], n, "{run}");
        assert_eq!(r["summary"]["retrieved"], kept, "{run}");
    }
    // The same rows in the same order, ranks and distances included.
    let cols = "role, dataset, split, episode_id, step, window_end, episode_len, distance, rank, \
                target_episode_id, target_step";
    let differing = scalar(
        &root,
        &format!(
            "SELECT count(*) FROM (\
             (SELECT {cols} FROM manifest WHERE run = 'piped' EXCEPT SELECT {cols} FROM manifest WHERE run = 'oracle') \
             UNION ALL \
             (SELECT {cols} FROM manifest WHERE run = 'oracle' EXCEPT SELECT {cols} FROM manifest WHERE run = 'piped'))"
        ),
    );
    assert_eq!(differing, "0");
    let piped = std::fs::read(root.join("retrievals/piped/manifest.parquet")).unwrap();
    let oracle_rows = sql_csv(
        &root,
        "SELECT role, dataset, episode_id, step, rank FROM manifest WHERE run = 'oracle'",
    );
    let piped_rows = sql_csv(
        &root,
        "SELECT role, dataset, episode_id, step, rank FROM manifest WHERE run = 'piped'",
    );
    assert_eq!(piped_rows, oracle_rows, "row order");
    assert!(!piped.is_empty());
    // The last frame kept is the `pri` twin of a tied pair; its `pri2` twin is left out.
    let last = scalar(
        &root,
        &format!(
            "SELECT m.dataset || ' ' || (SELECT count(*) FROM manifest t WHERE t.run = 'piped' \
             AND t.dataset = 'pri2' AND t.episode_id = m.episode_id AND t.step = m.step) \
             FROM manifest m WHERE m.run = 'piped' AND m.rank = {kept}"
        ),
    );
    assert_eq!(last, "pri 0");
}

#[test]
fn subtrajectory_retrieval_ranks_frames_by_their_best_dtw_window() {
    let tmp = tempfile::tempdir().unwrap();
    let root = root_with_embeddings(tmp.path());
    let r = retrieve(
        &root,
        &[
            "--unit",
            "subtrajectory",
            "--delta",
            "0.3",
            "--min-flow",
            "0.5",
        ],
    );
    let s = &r["summary"];
    assert_eq!(s["run"], "flow-subtrajectory-tgt");
    let n: u64 = scalar(
        &root,
        "SELECT count(*) FROM embeddings WHERE dataset = 'pri' AND max_magnitude >= 0.5",
    )
    .parse()
    .unwrap();
    assert_eq!(s["n_prior"], n);
    assert_eq!(s["retrieved"], (3 * n).div_ceil(10));
    // Ranked by distance; a kept frame inside a matched window (a finite distance) names the
    // target frame that starts its segment.
    let rows = sql_csv(
        &root,
        "SELECT episode_id, step, distance, target_episode_id IS NOT NULL FROM manifest \
         WHERE run = 'flow-subtrajectory-tgt' AND role = 'retrieved' ORDER BY rank",
    );
    let rows: Vec<Vec<String>> = rows
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let distances: Vec<f64> = rows.iter().map(|r| r[2].parse().unwrap()).collect();
    assert!(distances.windows(2).all(|w| w[0] <= w[1]), "{distances:?}");
    assert!(
        rows.iter()
            .all(|r| r[3] == "true" || r[2].parse::<f64>().unwrap().is_infinite()),
        "{rows:?}"
    );
    // The same frames in the same order from the definition, recomputed in numpy.
    let Some(py) = python_with_readers() else {
        return;
    };
    let model = s["model_id"].as_str().unwrap();
    let out = std::process::Command::new(py)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/oracles/subtrajectory.py"))
        .args([root.to_str().unwrap(), model, "tgt", "pri", "0.5", "300000"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want: Vec<(String, u64, f64)> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(want.len(), rows.len());
    let want: Vec<(String, u64, f64)> = want
        .into_iter()
        .map(|(e, s, d)| (e, s, if d < 0.0 { f64::INFINITY } else { d }))
        .collect();
    for (i, ((e, step, d), got)) in want.iter().zip(&rows).enumerate() {
        let got_d: f64 = got[2].parse().unwrap();
        if d.is_infinite() {
            assert!(
                got_d.is_infinite(),
                "rank {}: {got_d} where no window holds the frame",
                i + 1
            );
            continue;
        }
        assert!(
            (got_d - d).abs() <= 1e-4 * d.max(1.0),
            "rank {}: distance {got_d} against {d}",
            i + 1
        );
        // Frames may swap places only where their distances tie to rounding.
        if (e, step.to_string()) != (&got[0], got[1].clone()) {
            let near = |j: usize| j < want.len() && (want[j].2 - d).abs() <= 1e-4 * d.max(1.0);
            assert!(
                near(i + 1) || (i > 0 && near(i - 1)),
                "rank {}: {e}/{step} against {got:?}",
                i + 1
            );
        }
    }
}
