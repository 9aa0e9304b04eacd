//! HDF5 ingest (LIBERO, robomimic) of files written by h5py (`scripts/make_hdf5_fixtures.py`):
//! every dataset of every demo compared exactly with h5py's golden values (numeric columns by
//! the sha256 of their bytes, cameras by the sha256 of the decoded PNG pixels); attributes,
//! masks, numeric demo order, the opengl flip option, and the bad-input cases.

mod common;

use std::path::Path;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::DataType;
use common::*;
use serde_json::Value;

fn ingest(
    root: &Path,
    dataset: &str,
    format: &str,
    extra: &[&str],
    path: &Path,
) -> serde_json::Value {
    let mut args = vec![
        "ingest",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        dataset,
        "--format",
        format,
        "--json",
    ];
    args.extend_from_slice(extra);
    args.push(path.to_str().unwrap());
    let out = run(&args);
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // A run with failed units prints its summary and then fails.
    assert_eq!(
        out.status.success(),
        summary["units_failed"] == 0,
        "{summary} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    summary
}

/// The column's values for `rows` as little-endian bytes of its own element type.
fn le_bytes(col: &ArrayRef, rows: &[usize]) -> Vec<u8> {
    let mut out = Vec::new();
    for &r in rows {
        let one = col.slice(r, 1);
        let flat: ArrayRef = match one.data_type() {
            DataType::FixedSizeList(_, _) => one.as_fixed_size_list().values().clone(),
            _ => one,
        };
        let data = flat.to_data();
        let width = flat
            .data_type()
            .primitive_width()
            .expect("primitive column");
        let buf = &data.buffers()[0];
        let start = data.offset() * width;
        out.extend_from_slice(&buf.as_slice()[start..start + data.len() * width]);
    }
    out
}

fn png_pixels(col: &ArrayRef, rows: &[usize]) -> Vec<u8> {
    let s = col.as_struct();
    let bytes = s.column_by_name("bytes").unwrap().as_binary::<i32>();
    let fmt = s.column_by_name("format").unwrap().as_string::<i32>();
    let mut out = Vec::new();
    for &r in rows {
        assert_eq!(fmt.value(r), "png");
        let img =
            image::load_from_memory_with_format(bytes.value(r), image::ImageFormat::Png).unwrap();
        out.extend_from_slice(img.as_bytes());
    }
    out
}

/// Checks every dataset of the golden file against the ingested frames; returns demos seen.
fn check_file(root: &Path, dataset: &str, rel: &str) -> usize {
    let golden: Value =
        serde_json::from_slice(&std::fs::read(data_fixture("hdf5/golden.json")).unwrap()).unwrap();
    let g = &golden[rel];
    let frames = read_table(root, "frames", dataset);
    let file = Path::new(rel).file_name().unwrap().to_str().unwrap();
    let mut demos = std::collections::BTreeSet::new();
    for (path, entry) in g.as_object().unwrap() {
        let Some(rest) = path.strip_prefix("data/") else {
            continue;
        };
        let (demo, name) = rest.split_once('/').unwrap();
        demos.insert(demo.to_string());
        let rows = episode_rows(&frames, &format!("{file}#{demo}"));
        let shape: Vec<u64> = entry["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(rows.len() as u64, shape[0], "{path}: one row per step");
        let is_image = (name.starts_with("obs/") || name.starts_with("next_obs/"))
            && entry["dtype"] == "uint8"
            && shape.len() == 4;
        let column = if is_image {
            name.strip_prefix("obs/").unwrap_or(name)
        } else {
            name
        };
        let col = frames
            .column_by_name(column)
            .unwrap_or_else(|| panic!("{path} has no column {column}"));
        let bytes = if is_image {
            png_pixels(col, &rows)
        } else {
            le_bytes(col, &rows)
        };
        assert_eq!(
            sha256(&bytes),
            entry["sha256"].as_str().unwrap(),
            "{path}: values equal h5py's, in its dtype {}",
            entry["dtype"]
        );
    }
    demos.len()
}

#[test]
fn libero_and_robomimic_files_ingest_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let lib = "libero/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5";
    let s = ingest(
        &root,
        "libero",
        "libero",
        &[],
        &data_fixture(&format!("hdf5/{lib}")),
    );
    assert_eq!(
        (s["rows_written"].as_u64(), s["quarantined"].as_u64()),
        (Some(7), Some(0))
    );
    assert_eq!(check_file(&root, "libero", lib), 2);
    ingest(
        &root,
        "noops",
        "libero",
        &[],
        &data_fixture("hdf5/libero_no_noops"),
    );
    assert_eq!(
        check_file(
            &root,
            "noops",
            "libero_no_noops/pick_up_the_ketchup_demo.hdf5"
        ),
        2
    );
    let s = ingest(
        &root,
        "square",
        "robomimic",
        &[],
        &data_fixture("hdf5/robomimic"),
    );
    assert_eq!(
        (s["units_run"].as_u64(), s["rows_written"].as_u64()),
        (Some(2), Some(24))
    );
    for rel in [
        "robomimic/square_ph_image.hdf5",
        "robomimic/square_ph_image_gzip.hdf5",
    ] {
        assert_eq!(
            check_file(&root, "square", rel),
            3,
            "{rel}: contiguous and gzip-chunked read alike"
        );
    }

    let q = |sql: &str| sql_csv(&root, sql);
    // LIBERO: language from problem_info, else from the file name; attributes survive; the
    // opengl convention is recorded; ee_pos and the float64 source actions are kept.
    assert_eq!(
        q("SELECT dataset, language, image_convention, \"attr/num_samples\" AS n FROM episodes WHERE dataset IN ('libero', 'noops') ORDER BY dataset, source_record"),
        "dataset,language,image_convention,n\nlibero,put the black bowl on the plate,opengl,4\nlibero,put the black bowl on the plate,opengl,3\nnoops,pick up the ketchup,,\nnoops,pick up the ketchup,,\n"
    );
    assert_eq!(
        q("SELECT arrow_typeof(actions) AS a, arrow_typeof(action) AS c, arrow_typeof(ee_pos) AS e, arrow_typeof(state) AS s FROM frames WHERE dataset = 'libero' LIMIT 1"),
        "a,c,e,s\nFixedSizeList(7 x Float64),FixedSizeList(7 x Float32),FixedSizeList(3 x Float32),List(Float32)\n",
        "state is 8 wide in LIBERO and 9 in robomimic, so the shared table widens it to a List"
    );
    // robomimic: demos in numeric order, masks selectable in SQL, split from mask/valid.
    assert_eq!(
        q("SELECT source_record, split, array_to_string(masks, '|') AS m FROM episodes WHERE source_file = 'square_ph_image.hdf5' ORDER BY source_offset, source_record"),
        "source_record,split,m\n0,train,train\n2,train,train\n10,valid,valid\n"
    );
    let order =
        read_parquet(&root.join("episodes/dataset=square/part-square_ph_image.hdf5.parquet"));
    let ids: Vec<Val> = (0..order.num_rows())
        .flat_map(|r| values(order.column_by_name("episode_id").unwrap(), r))
        .collect();
    assert_eq!(
        ids,
        ["demo_0", "demo_2", "demo_10"]
            .map(|d| Val::S(format!("square_ph_image.hdf5#{d}")))
            .to_vec(),
        "numeric, not lexical"
    );
    assert_eq!(
        q("SELECT count(*) AS n FROM frames f JOIN episodes e USING (dataset, episode_id) WHERE array_has(e.masks, 'valid')"),
        "n\n10\n"
    );
}

#[test]
fn opengl_frames_flip_only_when_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let lib = data_fixture("hdf5/libero/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5");
    let (a, b) = (tmp.path().join("asis"), tmp.path().join("flipped"));
    ingest(&a, "l", "libero", &[], &lib);
    ingest(&b, "l", "libero", &["--flip-images"], &lib);
    let fa = read_table(&a, "frames", "l");
    let fb = read_table(&b, "frames", "l");
    let pa = png_pixels(fa.column_by_name("agentview_rgb").unwrap(), &[0]);
    let pb = png_pixels(fb.column_by_name("agentview_rgb").unwrap(), &[0]);
    let row = 128 * 3;
    let flipped: Vec<u8> = pa.chunks_exact(row).rev().flatten().copied().collect();
    assert_eq!(pb, flipped);
    let eb = read_table(&b, "episodes", "l");
    assert!(eb
        .column_by_name("images_flipped")
        .unwrap()
        .as_boolean()
        .value(0));
}

fn batch_col<'a>(b: &'a RecordBatch, name: &str) -> &'a ArrayRef {
    b.column_by_name(name).unwrap()
}

#[test]
fn bad_hdf5_files_name_file_and_dataset_and_keep_good_demos() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = data_fixture("hdf5/bad");
    let root = tmp.path().join("skip");
    let s = ingest(&root, "bad", "robomimic", &[], &bad);
    assert_eq!(
        (
            s["units_run"].as_u64(),
            s["units_failed"].as_u64(),
            s["quarantined"].as_u64()
        ),
        (Some(3), Some(1), Some(2))
    );
    let errors: Vec<Value> = std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let by_unit = |u: &str| {
        errors
            .iter()
            .find(|e| e["unit"] == format!("bad/{u}"))
            .unwrap()
            .clone()
    };
    let e = by_unit("corrupt_chunk.hdf5");
    assert_eq!(
        (e["key"].as_str(), e["record"].as_u64()),
        (Some("data/demo_2/obs/agentview_image"), Some(2))
    );
    assert!(e["file"].as_str().unwrap().ends_with("corrupt_chunk.hdf5"));
    let e = by_unit("short_actions.hdf5");
    assert!(
        e["reason"]
            .as_str()
            .unwrap()
            .contains("data/demo_2/actions has 2"),
        "{e}"
    );
    let e = by_unit("no_data_group.hdf5");
    assert!(
        e["reason"].as_str().unwrap().contains("no `data` group") && e["unit_failed"] == true,
        "{e}"
    );
    // The other demos of the damaged files are kept.
    for f in ["corrupt_chunk.hdf5", "short_actions.hdf5"] {
        let ep = read_parquet(&root.join(format!("episodes/dataset=bad/part-{f}.parquet")));
        let ids: Vec<Val> = (0..ep.num_rows())
            .flat_map(|r| values(batch_col(&ep, "episode_id"), r))
            .collect();
        assert_eq!(
            ids,
            vec![
                Val::S(format!("{f}#demo_0")),
                Val::S(format!("{f}#demo_10"))
            ]
        );
    }
    assert!(!root
        .join("frames/dataset=bad/part-no_data_group.hdf5.parquet")
        .exists());

    let froot = tmp.path().join("fail");
    let out = run(&[
        "ingest",
        "--root",
        froot.to_str().unwrap(),
        "--dataset",
        "bad",
        "--format",
        "robomimic",
        "--on-error",
        "fail",
        "--threads",
        "1",
        bad.join("short_actions.hdf5").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("short_actions.hdf5") && stderr.contains("data/demo_2/actions has 2"),
        "{stderr}"
    );
    assert!(parquet_files(&froot).is_empty(), "nothing partial written");
}
