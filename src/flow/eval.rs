//! `flowret flow-pair` and `flowret flow-eval`: one pair, or accuracy and speed on
//! ground-truth pairs named like the peer script names them (`*-img0.*`/`*-img1.*` with
//! `*-gt.flo`, FlyingChairs; `*_img1.*`/`*_img2.*` with `*_flow.flo`, mmflow), printing the
//! peer's JSON fields so both run side by side.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::color::{self, ColorMode, Planes};
use super::{flo, vis, FlowEstimator, FlowField};

/// Errors of the flow commands, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: cannot read image: {message}")]
    Image { path: PathBuf, message: String },
    #[error(transparent)]
    Flo(#[from] flo::FloError),
    #[error("{0}: no image pairs (*-img0/*-img1 or *_img1/*_img2) found")]
    NoPairs(PathBuf),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{a} is {wa}x{ha} but {b} is {wb}x{hb}")]
    SizeMismatch {
        a: PathBuf,
        b: PathBuf,
        wa: usize,
        ha: usize,
        wb: usize,
        hb: usize,
    },
}

/// Loads an image as the planes `mode` needs, resized to `size` (width, height) if given, by
/// area averaging (as the peer's `INTER_AREA`).
pub fn load_planes(
    path: &Path,
    size: Option<(u32, u32)>,
    mode: ColorMode,
) -> Result<Planes, EvalError> {
    let img = image::open(path).map_err(|e| EvalError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(Planes::from_image(
        &img,
        size.map(|(w, h)| (w as usize, h as usize)),
        mode,
    ))
}

/// Loads the two frames of a pair, which must come out the same size.
fn load_pair(
    a: &Path,
    b: &Path,
    size: Option<(u32, u32)>,
    mode: ColorMode,
) -> Result<(Planes, Planes), EvalError> {
    let (pa, pb) = (load_planes(a, size, mode)?, load_planes(b, size, mode)?);
    let (ga, gb) = (&pa.luma, &pb.luma);
    if (ga.width, ga.height) != (gb.width, gb.height) {
        return Err(EvalError::SizeMismatch {
            a: a.into(),
            b: b.into(),
            wa: ga.width,
            ha: ga.height,
            wb: gb.width,
            hb: gb.height,
        });
    }
    Ok((pa, pb))
}

/// The peer's pair naming, sorted.
pub fn find_pairs(dir: &Path) -> Result<Vec<(PathBuf, PathBuf, PathBuf)>, EvalError> {
    let rd = std::fs::read_dir(dir).map_err(|source| EvalError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut names: Vec<String> = rd
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    let mut out = Vec::new();
    for (first, second, gt) in [
        ("-img0.", "-img1.", "-gt.flo"),
        ("_img1.", "_img2.", "_flow.flo"),
    ] {
        for n in &names {
            if let Some((stem, ext)) = n.rsplit_once(first) {
                let b = format!("{stem}{second}{ext}");
                if names.contains(&b) {
                    out.push((dir.join(n), dir.join(b), dir.join(format!("{stem}{gt}"))));
                }
            }
        }
    }
    if out.is_empty() {
        return Err(EvalError::NoPairs(dir.to_path_buf()));
    }
    Ok(out)
}

/// The peer's report.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub estimator: String,
    pub pairs: usize,
    pub height: usize,
    pub width: usize,
    pub mean_epe: Option<f64>,
    pub epe_per_pair: Vec<f64>,
    /// Pairs per second, the estimator alone (best of `repeat` runs).
    pub pairs_per_s: f64,
    pub threads: usize,
}

/// Runs `est` on every pair of `dir`, seeing the pictures as `mode` says.
pub fn evaluate(
    est: &dyn FlowEstimator,
    dir: &Path,
    size: Option<(u32, u32)>,
    mode: ColorMode,
    threads: usize,
    repeat: usize,
) -> Result<EvalReport, EvalError> {
    let mut jobs = Vec::new();
    for (a, b, gt) in find_pairs(dir)? {
        let (ga, gb) = load_pair(&a, &b, size, mode)?;
        let truth = if gt.exists() {
            Some(flo::read(&gt)?.resized(ga.luma.width, ga.luma.height))
        } else {
            None
        };
        jobs.push((ga, gb, truth));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| EvalError::Io {
            path: dir.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
    let mut best = f64::INFINITY;
    let mut flows: Vec<FlowField> = Vec::new();
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        flows = pool.install(|| {
            jobs.par_iter()
                .map(|(a, b, _)| color::estimate(est, a, b))
                .collect()
        });
        best = best.min(t.elapsed().as_secs_f64());
    }
    let epes: Vec<f64> = jobs
        .iter()
        .zip(&flows)
        .filter_map(|((_, _, t), f)| t.as_ref().map(|t| f.mean_epe(t)))
        .collect();
    Ok(EvalReport {
        estimator: est.name().to_string(),
        pairs: jobs.len(),
        height: jobs[0].0.luma.height,
        width: jobs[0].0.luma.width,
        mean_epe: (!epes.is_empty()).then(|| epes.iter().sum::<f64>() / epes.len() as f64),
        epe_per_pair: epes,
        pairs_per_s: jobs.len() as f64 / best,
        threads,
    })
}

/// Flow of one pair, written as `.flo` and optionally as a Middlebury-coloured PNG.
pub fn flow_pair(
    est: &dyn FlowEstimator,
    a: &Path,
    b: &Path,
    out: &Path,
    png: Option<&Path>,
    size: Option<(u32, u32)>,
    mode: ColorMode,
) -> Result<FlowField, EvalError> {
    let (pa, pb) = load_pair(a, b, size, mode)?;
    let f = color::estimate(est, &pa, &pb);
    flo::write(out, &f)?;
    if let Some(p) = png {
        let rgb = vis::colorize(&f);
        image::save_buffer(
            p,
            &rgb,
            f.width as u32,
            f.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| EvalError::Image {
            path: p.to_path_buf(),
            message: e.to_string(),
        })?;
    }
    Ok(f)
}
