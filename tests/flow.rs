//! Optical flow on the real ground-truth fixtures: `.flo` files read as their writers wrote
//! them, `flow-eval` prints the peer's fields and beats the zero-flow baseline, `flow-pair`
//! writes a `.flo` and a Middlebury PNG.

mod common;

use common::*;
use flowret::flow::{flo, FlowField};

#[test]
fn flo_files_read_and_round_trip() {
    let Some(dir) = shared_fixture("flow") else {
        return;
    };
    let chairs = flo::read(&dir.join("flyingchairs/0000000-gt.flo")).unwrap();
    assert_eq!((chairs.width, chairs.height), (512, 384));
    let mm = flo::read(&dir.join("mmflow/00001_flow.flo")).unwrap();
    assert_eq!((mm.width, mm.height), (50, 50));
    let tmp = tempfile::tempdir().unwrap();
    flo::write(&tmp.path().join("x.flo"), &mm).unwrap();
    assert_eq!(flo::read(&tmp.path().join("x.flo")).unwrap(), mm);
    std::fs::write(tmp.path().join("bad.flo"), b"PIEH....").unwrap();
    let err = flo::read(&tmp.path().join("bad.flo"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad.flo") && err.contains("12-byte header"),
        "{err}"
    );
}

#[test]
fn flow_eval_reports_the_peer_fields_and_beats_zero_flow() {
    let Some(dir) = shared_fixture("flow") else {
        return;
    };
    for (sub, size) in [("mmflow", None), ("flyingchairs", Some("128x96"))] {
        let mut args = vec!["flow-eval", "--pairs"];
        let d = dir.join(sub);
        args.push(d.to_str().unwrap());
        if let Some(s) = size {
            args.extend(["--size", s]);
        }
        let r: serde_json::Value = serde_json::from_slice(&run_ok(&args).stdout).unwrap();
        for k in [
            "pairs",
            "height",
            "width",
            "mean_epe",
            "epe_per_pair",
            "pairs_per_s",
        ] {
            assert!(r.get(k).is_some(), "{sub}: field {k}");
        }
        // The zero field's EPE on the same pairs at the same size.
        let pairs = flowret::flow::eval::find_pairs(&d).unwrap();
        let (w, h) = (
            r["width"].as_u64().unwrap() as usize,
            r["height"].as_u64().unwrap() as usize,
        );
        let zero: f64 = pairs
            .iter()
            .map(|(_, _, gt)| {
                FlowField::zeros(w, h).mean_epe(&flo::read(gt).unwrap().resized(w, h))
            })
            .sum::<f64>()
            / pairs.len() as f64;
        let epe = r["mean_epe"].as_f64().unwrap();
        assert!(epe < zero, "{sub}: EPE {epe} vs zero flow {zero}");
    }
}

#[test]
fn flow_pair_writes_flo_and_png() {
    let Some(dir) = shared_fixture("flow/mmflow") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (out, png) = (tmp.path().join("f.flo"), tmp.path().join("f.png"));
    run_ok(&[
        "flow-pair",
        dir.join("00001_img1.ppm").to_str().unwrap(),
        dir.join("00001_img2.ppm").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert_eq!(flo::read(&out).unwrap().width, 50);
    assert_eq!(image::open(&png).unwrap().width(), 50);
}

/// OpenCV 5.1 DIS `medium`'s mean EPE on the fixtures (`scripts/peers/dis_flow_eval.py --preset medium`, the
/// issue's and the README's figures): FlyingChairs at full size, FlyingChairs at 128x96,
/// mmflow.
const OPENCV_MEDIUM_EPE: [(&str, Option<&str>, f64); 3] = [
    ("flyingchairs", None, 3.64),
    ("flyingchairs", Some("128x96"), 1.22),
    ("mmflow", None, 0.90),
];

#[test]
fn default_preset_is_as_accurate_as_opencv_medium_and_the_first_minimum_rule_is_what_gets_it_there()
{
    let Some(dir) = shared_fixture("flow") else {
        return;
    };
    let epe = |sub: &str, size: Option<&str>, extra: &[&str]| -> f64 {
        let d = dir.join(sub);
        let mut args = vec!["flow-eval", "--pairs", d.to_str().unwrap(), "--repeat", "1"];
        if let Some(s) = size {
            args.extend(["--size", s]);
        }
        args.extend(extra);
        let r: serde_json::Value = serde_json::from_slice(&run_ok(&args).stdout).unwrap();
        r["mean_epe"].as_f64().unwrap()
    };
    let defaults: Vec<f64> = OPENCV_MEDIUM_EPE
        .iter()
        .map(|&(sub, size, medium)| {
            let default = epe(sub, size, &[]);
            assert!(
                default <= medium,
                "{sub} {size:?}: default EPE {default} vs OpenCV medium {medium}"
            );
            default
        })
        .collect();
    // Letting the least SSD visited win (the estimator before the escape ratio) drifts to
    // false matches on FlyingChairs: 3.43 px against 3.02 at full size (the first case above).
    let (kept, least) = (
        defaults[0],
        epe("flyingchairs", None, &["--escape-ratio", "1"]),
    );
    assert!(kept < least - 0.2, "escape ratio 0.5: {kept}, 1: {least}");
    let refused = run(&[
        "flow-eval",
        "--pairs",
        dir.join("mmflow").to_str().unwrap(),
        "--escape-ratio",
        "1.5",
    ]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && stderr.contains("--escape-ratio 1.5"),
        "{stderr}"
    );
}
