//! The retrieval report (`flowret report`; its charts are [`crate::chart`]'s) (`flowret report`), an HTML page with its figures:
//!
//! 1. for a few target frames, the frame, its flow overlay, and the top retrieved prior frames
//!    with theirs (the paper's qualitative figure);
//! 2. the composition of the retrieved set per task phase, useful vs adversarial, where the
//!    frames carry those labels (peg world's `steps/label_role` and `steps/label_phase`);
//! 3. the distribution of the retrieved frames' distances with the threshold eta;
//! 4. the loss curves of the run's VAE and of the policies trained on its manifest, with their
//!    closed-loop results and rollouts.
//!
//! Everything the page shows is copied under `reports/<name>/`, so the folder is
//! self-contained (open it from disk or from any static file server).

use arrow::array::{Array, AsArray};
use arrow::datatypes::{DataType, Float32Type, UInt32Type};
use datafusion::prelude::SessionContext;

use crate::chart as plot;
use crate::records::retrieval::RetrievalSummary;
use crate::sql;
use crate::store::{layout, Root};

/// Target frames shown in the qualitative figure.
const QUALITATIVE_TARGETS: usize = 3;
/// Retrieved frames shown per target frame.
const QUALITATIVE_MATCHES: usize = 4;
/// Bins of the distance histogram.
const HISTOGRAM_BINS: usize = 30;
/// The label columns peg world writes (and any dataset mapped with the same names).
const ROLE_LABEL: &str = "steps/label_role";
const PHASE_LABEL: &str = "steps/label_phase";

/// Errors writing a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Sql(#[from] sql::SqlError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Plot(#[from] plot::PlotError),
    /// Data the report needs that is missing or malformed; the message says which.
    #[error("{0}")]
    Data(String),
}

/// A frame and its flow at the flow's resolution: the frame, the flow's target frame, the
/// flow drawn over the frame, and the flow's colour coding (RGB, `width x height`).
pub struct FramePanels {
    pub width: u32,
    pub height: u32,
    pub frame: Vec<u8>,
    pub next: Vec<u8>,
    pub overlay: Vec<u8>,
    pub colour: Vec<u8>,
}

/// Reads the flow of `(dataset, episode_id, step)` and its two frames through SQL.
pub fn frame_panels(
    ctx: &SessionContext,
    dataset: &str,
    episode_id: &str,
    step: u32,
) -> Result<FramePanels, ReportError> {
    let bad = ReportError::Data;
    let batches = crate::store::runtime().block_on(sql::query(
        ctx,
        &format!(
            "SELECT camera, k_effective, width, height, flow FROM flows \
             WHERE dataset = {} AND episode_id = {} AND step = {step}",
            sql::literal(dataset),
            sql::literal(episode_id)
        ),
    ))?;
    let row = batches.iter().find(|b| b.num_rows() > 0).ok_or_else(|| {
        bad(format!(
            "no flow for dataset {dataset} episode {episode_id} step {step}"
        ))
    })?;
    let camera = row.column(0).as_string::<i32>().value(0).to_string();
    let gap = row.column(1).as_primitive::<UInt32Type>().value(0);
    let w = row.column(2).as_primitive::<UInt32Type>().value(0);
    let h = row.column(3).as_primitive::<UInt32Type>().value(0);
    // As stored (f16 or f32, fixed-size) or as SQL shows it when datasets' field sizes differ
    // (a variable-size list): one cast reads them all.
    let as_f32_list = DataType::List(std::sync::Arc::new(
        arrow::datatypes::Field::new_list_field(DataType::Float32, true),
    ));
    let flow = arrow::compute::cast(row.column(4), &as_f32_list)
        .map_err(|e| bad(format!("the flow column cannot be read as floats: {e}")))?;
    let uv = flow
        .as_list::<i32>()
        .value(0)
        .as_primitive::<Float32Type>()
        .values()
        .to_vec();
    if uv.len() != 2 * w as usize * h as usize {
        return Err(bad(format!(
            "episode {episode_id} step {step}: the field holds {} values, not 2 x {w} x {h}",
            uv.len()
        )));
    }
    let field = crate::flow::FlowField {
        width: w as usize,
        height: h as usize,
        uv,
    };
    let pictures = crate::store::runtime().block_on(sql::query(
        ctx,
        &format!(
            "SELECT step, \"{camera}\" FROM frames WHERE dataset = {} AND episode_id = {} AND step IN ({step}, {}) ORDER BY step",
            sql::literal(dataset),
            sql::literal(episode_id),
            step + gap
        ),
    ))?;
    let mut rgb: Vec<Vec<u8>> = Vec::new();
    for b in &pictures {
        let images = b.column(1).as_struct();
        let bytes = images
            .column_by_name("bytes")
            .ok_or_else(|| bad(format!("camera {camera} has no bytes")))?
            .as_binary::<i32>();
        for i in 0..b.num_rows() {
            let img = image::load_from_memory(bytes.value(i))
                .map_err(|e| bad(format!("episode {episode_id}: {camera}: {e}")))?
                .resize_exact(w, h, image::imageops::FilterType::Triangle)
                .to_rgb8();
            rgb.push(img.into_raw());
        }
    }
    if gap == 0 {
        rgb.push(rgb.first().cloned().unwrap_or_default());
    }
    if rgb.len() != 2 {
        return Err(bad(format!(
            "frames of episode {episode_id} steps {step} and {} not found",
            step + gap
        )));
    }
    let next = rgb.pop().unwrap_or_default();
    let frame = rgb.pop().unwrap_or_default();
    Ok(FramePanels {
        width: w,
        height: h,
        overlay: crate::flow::vis::overlay(&frame, &field),
        colour: crate::flow::vis::colorize(&field),
        frame,
        next,
    })
}

/// True when the `frames` table has every one of `columns` (e.g. peg world's labels).
pub fn frames_have(ctx: &SessionContext, columns: &[&str]) -> bool {
    crate::store::runtime()
        .block_on(ctx.table("frames"))
        .map(|t| {
            let s = t.schema();
            columns
                .iter()
                .all(|c| s.fields().iter().any(|f| f.name() == c))
        })
        .unwrap_or(false)
}

/// Per retrieval run, the share of its retrieved frames labelled `useful` (empty when the
/// frames carry no role label).
pub fn useful_share_by_run(
    ctx: &SessionContext,
) -> Result<std::collections::HashMap<String, f64>, ReportError> {
    let mut shares = std::collections::HashMap::new();
    if !frames_have(ctx, &[ROLE_LABEL]) {
        return Ok(shares);
    }
    let q = format!(
        "SELECT m.run, avg(CASE WHEN f.\"{ROLE_LABEL}\" = 'useful' THEN 1.0 ELSE 0.0 END) AS useful \
         FROM manifest m JOIN frames f ON f.dataset = m.dataset AND f.split = m.split \
         AND f.episode_id = m.episode_id AND f.step = m.step WHERE m.role = 'retrieved' GROUP BY m.run"
    );
    let batches = crate::store::runtime().block_on(sql::query(ctx, &q))?;
    shares.extend(strings(&batches, 0)?.into_iter().zip(numbers(&batches, 1)?));
    Ok(shares)
}

/// HTML-escapes text.
fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The retrieval runs of the root (`retrievals/<run>/summary.json`), sorted by name; a file
/// that is not a summary stops the report with its error.
fn summaries(root: &Root) -> Result<Vec<RetrievalSummary>, ReportError> {
    let all = crate::records::retrieval::summaries(root)?;
    if let Some(e) = all.unreadable.into_iter().next() {
        return Err(ReportError::Data(e.to_string()));
    }
    Ok(all.runs)
}

/// The run's fields the report lists, each as `summary.json` writes it (strings without their
/// quotes).
fn listed_fields(s: &RetrievalSummary) -> [(&'static str, String); 11] {
    fn text(v: &impl serde::Serialize) -> String {
        serde_json::to_string(v)
            .unwrap_or_default()
            .trim_matches('"')
            .to_string()
    }
    [
        ("method", text(&s.method)),
        ("strategy", text(&s.strategy)),
        ("target", text(&s.target)),
        ("delta", text(&s.delta)),
        ("threshold", text(&s.threshold)),
        ("min_flow", text(&s.min_flow)),
        ("n_prior", text(&s.n_prior)),
        ("n_target", text(&s.n_target)),
        ("retrieved", text(&s.retrieved)),
        ("eta", text(&s.eta)),
        ("model_id", text(&s.model_id)),
    ]
}

/// The trained policies (`policies/<name>/policy.json`) with their last peg-world evaluation.
fn policies(
    root: &Root,
) -> Result<
    Vec<(
        crate::stages::train_policy::PolicyInfo,
        Option<crate::stages::eval_policy::EvalReport>,
    )>,
    ReportError,
> {
    let mut out = Vec::new();
    for o in root.list(layout::POLICIES)? {
        let Some(name) = o
            .rel
            .strip_prefix(&format!("{}/", layout::POLICIES))
            .and_then(|r| r.strip_suffix("/policy.json"))
        else {
            continue;
        };
        let Some(info) = crate::records::policy::read_info(root, name)
            .map_err(|e| ReportError::Data(e.to_string()))?
        else {
            continue;
        };
        let eval = crate::stages::eval_policy::read_report(
            root,
            name,
            crate::stages::eval_policy::Env::PegWorld,
        )
        .map_err(|e| ReportError::Data(e.to_string()))?;
        out.push((info, eval));
    }
    out.sort_by(|a, b| a.0.policy.cmp(&b.0.policy));
    Ok(out)
}

/// One string column of a query's batches (dictionary or plain).
fn strings(
    batches: &[arrow::record_batch::RecordBatch],
    col: usize,
) -> Result<Vec<String>, ReportError> {
    let mut out = Vec::new();
    for b in batches {
        let c = arrow::compute::cast(b.column(col), &DataType::Utf8)
            .map_err(|e| ReportError::Data(e.to_string()))?;
        let s = c.as_string::<i32>();
        out.extend((0..s.len()).map(|i| s.value(i).to_string()));
    }
    Ok(out)
}

/// One numeric column of a query's batches, as f64 (NULL as NaN).
fn numbers(
    batches: &[arrow::record_batch::RecordBatch],
    col: usize,
) -> Result<Vec<f64>, ReportError> {
    let mut out = Vec::new();
    for b in batches {
        let c = arrow::compute::cast(b.column(col), &DataType::Float64)
            .map_err(|e| ReportError::Data(e.to_string()))?;
        let v = c.as_primitive::<arrow::datatypes::Float64Type>();
        out.extend((0..v.len()).map(|i| if v.is_valid(i) { v.value(i) } else { f64::NAN }));
    }
    Ok(out)
}

/// Writes the report of `runs` (all retrieval runs when empty) to
/// `reports/<name>/index.html` (`name`: the run, or `all`) and returns the page's path.
pub fn write_report(root: &Root, runs: &[String]) -> Result<String, ReportError> {
    let all = summaries(root)?;
    let chosen: Vec<&RetrievalSummary> = if runs.is_empty() {
        all.iter().collect()
    } else {
        let mut v = Vec::new();
        for r in runs {
            v.push(all.iter().find(|s| &s.run == r).ok_or_else(|| {
                ReportError::Data(format!(
                    "{}: no retrieval run {r:?} (runs: {:?})",
                    root.display(),
                    all.iter().map(|s| s.run.as_str()).collect::<Vec<_>>()
                ))
            })?);
        }
        v
    };
    if chosen.is_empty() {
        return Err(ReportError::Data(format!(
            "{}: no retrieval runs to report (run `flowret retrieve` first)",
            root.display()
        )));
    }
    let name = match runs {
        [one] => one.clone(),
        _ => "all".to_string(),
    };
    let dir = format!("{}/{name}", layout::REPORTS);
    let (ctx, _) = sql::open_session(root)?;
    let labelled = frames_have(&ctx, &[ROLE_LABEL, PHASE_LABEL]);
    let trained = policies(root)?;
    let mut html = String::from(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>flowret retrieval report</title>\n\
         <style>body{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em}\
         img{max-width:100%;border:1px solid #ddd}table{border-collapse:collapse}\
         td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f4f4f4}\
         td:first-child{text-align:left}</style></head><body>\n<h1>flowret retrieval report</h1>\n",
    );
    html.push_str(&format!(
        "<p>Root: <code>{}</code></p>\n",
        esc(root.display())
    ));
    let evaluated: Vec<_> = trained.iter().filter(|(_, e)| e.is_some()).collect();
    if !evaluated.is_empty() {
        html.push_str("<h2>Policies in closed loop</h2>\n<table><tr><th>policy</th><th>manifest</th><th>method</th><th>lambda</th><th>target share</th><th>success</th><th>95% CI</th><th>wrong peg</th><th>episodes</th></tr>\n");
        for (p, e) in &evaluated {
            let Some(e) = e else { continue };
            html.push_str(&format!(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.0}%</td><td>{:.0}-{:.0}%</td><td>{}</td><td>{}</td></tr>\n",
                esc(&p.policy), esc(&p.manifest), esc(&p.method), p.options.flow_weight,
                p.options.target_share, 100.0 * e.success_rate, 100.0 * e.ci95.0,
                100.0 * e.ci95.1, e.wrong_peg, e.episodes
            ));
        }
        html.push_str("</table>\n");
    }
    for s in chosen {
        let run = s.run.clone();
        let rl = sql::literal(&run);
        html.push_str(&format!("<h2>Run <code>{}</code></h2>\n<p>", esc(&run)));
        for (k, v) in listed_fields(s) {
            html.push_str(&format!("{k}: <b>{}</b> &nbsp; ", esc(&v)));
        }
        html.push_str("</p>\n");
        let fig = |f: &str| format!("{dir}/{run}-{f}.png");

        // (1) The qualitative figure.
        let targets = crate::store::runtime().block_on(sql::query(&ctx, &format!(
            "SELECT target_episode_id, target_step, count(*) AS n FROM manifest WHERE run = {rl} AND role = 'retrieved' \
             AND target_episode_id IS NOT NULL GROUP BY 1, 2 ORDER BY n DESC, 1, 2 LIMIT {QUALITATIVE_TARGETS}")))?;
        let (t_eps, t_steps) = (strings(&targets, 0)?, numbers(&targets, 1)?);
        let target_ds = s.target.as_str();
        let mut rows = Vec::new();
        let mut captions = Vec::new();
        let mut size = None;
        for (ep, st) in t_eps.iter().zip(&t_steps) {
            let st = *st as u32;
            let matches = crate::store::runtime().block_on(sql::query(&ctx, &format!(
                "SELECT dataset, episode_id, step, distance FROM manifest WHERE run = {rl} AND role = 'retrieved' \
                 AND target_episode_id = {} AND target_step = {st} ORDER BY distance, dataset, episode_id, step LIMIT {QUALITATIVE_MATCHES}",
                sql::literal(ep))))?;
            let t = frame_panels(&ctx, target_ds, ep, st)?;
            size.get_or_insert((t.width, t.height));
            if size != Some((t.width, t.height)) {
                continue;
            }
            let mut row = vec![t.frame, t.overlay];
            let mut cap = format!("target {} step {st}", esc(ep));
            let (ds, eps, steps, dists) = (
                strings(&matches, 0)?,
                strings(&matches, 1)?,
                numbers(&matches, 2)?,
                numbers(&matches, 3)?,
            );
            for i in 0..ds.len() {
                let p = frame_panels(&ctx, &ds[i], &eps[i], steps[i] as u32)?;
                if (p.width, p.height) != (t.width, t.height) {
                    continue;
                }
                row.push(p.frame);
                row.push(p.overlay);
                cap.push_str(&format!(
                    " | {} {} step {} (d = {:.3})",
                    esc(&ds[i]),
                    esc(&eps[i]),
                    steps[i],
                    dists[i]
                ));
            }
            rows.push(row);
            captions.push(cap);
        }
        html.push_str("<h3>Target frames and their nearest retrieved frames</h3>\n");
        if let Some((w, h)) = size {
            root.write(&fig("matches"), plot::panel_grid(&rows, w, h)?.into())?;
            html.push_str(&format!(
                "<p>Each row: a target frame and its flow overlay, then its nearest retrieved prior frames with theirs.</p>\n<img src=\"{run}-matches.png\" alt=\"target frames and matches\">\n<ol>"
            ));
            for c in captions {
                html.push_str(&format!("<li>{c}</li>"));
            }
            html.push_str("</ol>\n");
        } else {
            html.push_str("<p>No retrieved frame names a matched target frame in this run.</p>\n");
        }

        // (2) Composition per phase.
        if labelled {
            let comp = crate::store::runtime().block_on(sql::query(
                &ctx,
                &format!(
                    "SELECT f.\"{PHASE_LABEL}\" AS phase, \
                 count(*) FILTER (WHERE f.\"{ROLE_LABEL}\" = 'useful') AS useful, \
                 count(*) FILTER (WHERE f.\"{ROLE_LABEL}\" = 'adversarial') AS adversarial, \
                 avg(f.step) AS at \
                 FROM manifest m JOIN frames f ON f.dataset = m.dataset AND f.split = m.split \
                 AND f.episode_id = m.episode_id AND f.step = m.step \
                 WHERE m.run = {rl} AND m.role = 'retrieved' GROUP BY 1 ORDER BY at"
                ),
            ))?;
            let (phases, useful, adv) =
                (strings(&comp, 0)?, numbers(&comp, 1)?, numbers(&comp, 2)?);
            let chart = plot::BarChart {
                categories: phases.iter().map(|p| p.to_uppercase()).collect(),
                series: vec![
                    ("USEFUL".into(), useful.clone()),
                    ("ADVERSARIAL".into(), adv.clone()),
                ],
                stacked: false,
                marker: None,
                y_label: "RETRIEVED FRAMES".into(),
            };
            root.write(&fig("composition"), plot::bars(&chart)?.into())?;
            html.push_str(&format!("<h3>Retrieved frames per task phase</h3>\n<img src=\"{run}-composition.png\" alt=\"composition per phase\">\n<table><tr><th>phase</th><th>useful</th><th>adversarial</th><th>useful share</th></tr>"));
            for i in 0..phases.len() {
                let t = useful[i] + adv[i];
                html.push_str(&format!(
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td></tr>",
                    esc(&phases[i]),
                    useful[i],
                    adv[i],
                    if t > 0.0 { useful[i] / t } else { 0.0 }
                ));
            }
            html.push_str("</table>\n");
        }

        // (3) Distance distribution.
        let label_col = if labelled {
            format!("f.\"{ROLE_LABEL}\"")
        } else {
            "'retrieved'".to_string()
        };
        let dist = crate::store::runtime().block_on(sql::query(&ctx, &format!(
            "SELECT m.distance, {label_col} FROM manifest m JOIN frames f ON f.dataset = m.dataset AND f.split = m.split \
             AND f.episode_id = m.episode_id AND f.step = m.step WHERE m.run = {rl} AND m.role = 'retrieved'")))?;
        let (d, roles) = (numbers(&dist, 0)?, strings(&dist, 1)?);
        // The threshold as the decimal summary.json holds, read as f64 (not the f32 widened).
        let eta = s
            .eta
            .and_then(|e| e.to_string().parse::<f64>().ok())
            .unwrap_or(f64::NAN);
        let hi = d
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(if eta.is_finite() { eta } else { 0.0 });
        let width = if hi > 0.0 {
            hi / HISTOGRAM_BINS as f64
        } else {
            1.0
        };
        let mut names: Vec<String> = roles.clone();
        // Useful before adversarial (reverse order), as in the composition chart.
        names.sort_by(|a, b| b.cmp(a));
        names.dedup();
        let mut series: Vec<(String, Vec<f64>)> = names
            .iter()
            .map(|n| (n.to_uppercase(), vec![0.0; HISTOGRAM_BINS]))
            .collect();
        for (v, r) in d.iter().zip(&roles) {
            if !v.is_finite() {
                continue;
            }
            let bin = ((v / width) as usize).min(HISTOGRAM_BINS - 1);
            if let Some(j) = names.iter().position(|n| n == r) {
                series[j].1[bin] += 1.0;
            }
        }
        let chart = plot::BarChart {
            categories: (0..HISTOGRAM_BINS)
                .map(|i| {
                    if i % 5 == 0 {
                        format!("{:.2}", i as f64 * width)
                    } else {
                        String::new()
                    }
                })
                .collect(),
            series,
            stacked: true,
            marker: eta
                .is_finite()
                .then(|| (eta / width, format!("ETA {eta:.3}"))),
            y_label: "RETRIEVED FRAMES PER DISTANCE BIN".into(),
        };
        root.write(&fig("distances"), plot::bars(&chart)?.into())?;
        html.push_str(&format!(
            "<h3>Distance to the nearest target frame</h3>\n<p>{} retrieved frames, bins of {width:.4}; the dashed line is the threshold eta = {eta:.4}.</p>\n<img src=\"{run}-distances.png\" alt=\"distance distribution\">\n",
            d.len()
        ));

        // (4) Loss curves and policies.
        html.push_str("<h3>Training</h3>\n");
        if let Some(model) = s.model_id.as_deref() {
            if let Some(png) =
                root.read(&format!("{}/{model}/loss.png", crate::model::store::MODELS))?
            {
                root.write(&fig("vae-loss"), png)?;
                html.push_str(&format!("<p>VAE <code>{}</code> loss:</p>\n<img src=\"{run}-vae-loss.png\" alt=\"VAE loss curve\">\n", esc(model)));
            }
        }
        for (p, e) in trained.iter().filter(|(p, _)| p.manifest == run) {
            let pdir = format!("{}/{}", layout::POLICIES, p.policy);
            if let Some(png) = root.read(&format!("{pdir}/loss.png"))? {
                root.write(&fig(&format!("policy-{}-loss", p.policy)), png)?;
                html.push_str(&format!(
                    "<p>Policy <code>{0}</code> (lambda {1}, target share {2}): action-chunk and flow losses.</p>\n<img src=\"{run}-policy-{0}-loss.png\" alt=\"policy {0} loss curve\">\n",
                    esc(&p.policy), p.options.flow_weight, p.options.target_share
                ));
            }
            if let Some(e) = e {
                html.push_str(&format!(
                    "<p>{} in {}: {} of {} episodes succeeded ({:.0}%, 95% CI {:.0}-{:.0}%).</p>\n",
                    esc(&p.policy),
                    esc(&e.env),
                    e.successes,
                    e.episodes,
                    100.0 * e.success_rate,
                    100.0 * e.ci95.0,
                    100.0 * e.ci95.1
                ));
                for (i, strip) in e.strips.iter().enumerate() {
                    if let Some(png) = root.read(strip)? {
                        let f = format!("policy-{}-rollout{i}", p.policy);
                        root.write(&fig(&f), png)?;
                        html.push_str(&format!(
                            "<img src=\"{run}-{f}.png\" alt=\"rollout {i} of {}\"><br>\n",
                            esc(&p.policy)
                        ));
                    }
                }
            }
        }
    }
    // Marks each picture once the page has loaded: `data-loaded="yes"` when it decoded, "no"
    // when it did not, so a headless browser's dumped DOM shows whether every figure loads.
    html.push_str(
        "<script>window.addEventListener('load',()=>{for(const i of document.images)\
         {i.dataset.loaded=(i.complete&&i.naturalWidth>0)?'yes':'no';}\
         document.body.dataset.images=document.images.length;});</script>\n",
    );
    html.push_str("</body></html>\n");
    let page = format!("{dir}/index.html");
    root.write(&page, html.into_bytes().into())?;
    Ok(format!("{}/{page}", root.display().trim_end_matches('/')))
}
