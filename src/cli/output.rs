//! One output layer: every command's result is printed either as the table a person reads or,
//! with `--json`, as one JSON document a script reads; `main` calls [`emit`] and knows neither.

use flowret::app::{IngestReport, PolicyReport, RetrieveReport, TrainReport};
use flowret::bench::flow::FlowBenchReport;
use flowret::bench::flow_storage::FlowStorageReport;
use flowret::bench::pipeline::PipelineBenchReport;
use flowret::bench::retrieve::RetrieveBenchReport;
use flowret::bench::scenes::ScenesBenchReport;
use flowret::bench::vae::VaeBenchReport;
use flowret::export::lerobot::LeRobotReport;
use flowret::job::{RunSummary, StageStatus};
use flowret::stages::embed::GcSummary;
use flowret::stages::eval_policy::EvalReport;

/// A command's result in its two forms.
pub trait Output {
    /// The result as one JSON document (what `--json` prints).
    fn json(&self) -> serde_json::Result<String>;
    /// The result as text for a person: a table or a few lines, ending in a newline.
    fn table(&self) -> String;
}

/// Prints `result` as JSON when `json`, else as its table.
pub fn emit(result: &impl Output, json: bool) -> serde_json::Result<()> {
    if json {
        println!("{}", result.json()?);
    } else {
        print!("{}", result.table());
    }
    Ok(())
}

/// `Output` for a result that is its own JSON document, with the function that draws its table.
macro_rules! output {
    ($($ty:ty => $table:expr),+ $(,)?) => {$(
        impl Output for $ty {
            fn json(&self) -> serde_json::Result<String> {
                serde_json::to_string_pretty(self)
            }
            fn table(&self) -> String {
                $table(self)
            }
        }
    )+};
}

output! {
    IngestReport => flowret::app::format_ingest,
    RunSummary => flowret::app::format_run,
    TrainReport => flowret::app::format_train,
    PolicyReport => flowret::app::format_policy,
    EvalReport => flowret::app::format_eval,
    RetrieveReport => flowret::app::format_retrieve,
    ScenesBenchReport => flowret::bench::scenes::format,
    PipelineBenchReport => flowret::bench::pipeline::format,
    FlowStorageReport => flowret::bench::flow_storage::format,
    FlowBenchReport => flowret::bench::flow::format,
    VaeBenchReport => flowret::bench::vae::format,
    RetrieveBenchReport => retrieve_bench_table,
    LeRobotReport => flowret::app::format_export,
}

/// `flowret status`: the root and its stages.
pub struct Status<'a> {
    pub root: &'a str,
    pub stages: &'a [StageStatus],
}

impl Output for Status<'_> {
    fn json(&self) -> serde_json::Result<String> {
        // Through a JSON value, whose objects list their keys in sorted order (the shape
        // `flowret status --json` documents), not in the fields' declaration order.
        serde_json::to_string_pretty(
            &serde_json::json!({ "root": self.root, "stages": self.stages }),
        )
    }
    fn table(&self) -> String {
        flowret::app::format_status(self.root, self.stages)
    }
}

/// `flowret gc`: what was (or, in a dry run, would be) removed.
pub struct Gc<'a> {
    pub summary: &'a GcSummary,
    pub dry_run: bool,
}

impl Output for Gc<'_> {
    fn json(&self) -> serde_json::Result<String> {
        serde_json::to_string_pretty(self.summary)
    }
    fn table(&self) -> String {
        let s = self.summary;
        let verb = if self.dry_run {
            "would remove"
        } else {
            "removed"
        };
        format!(
            "kept embeddings of {:?}; {verb} {} files ({} bytes) and {} ledger records\n",
            s.kept_models,
            s.removed_files.len(),
            s.bytes,
            s.removed_records
        )
    }
}

fn retrieve_bench_table(r: &RetrieveBenchReport) -> String {
    let mut out = format!(
        "retrieve n = {} x m = {}, d = {}, delta {}: {} retrieved; bare kernel {:.2}s, whole run {:.2}s (query {:.2}s): {:.2}x the kernel (best against best; median of adjacent pairs {:.2}x)\n",
        r.n, r.m, r.d, r.delta, r.retrieved, r.kernel_seconds, r.retrieve_seconds, r.query_seconds, r.overhead, r.paired_overhead_median
    );
    for a in &r.auto_rules {
        out.push_str(&format!(
            "  --delta auto --auto-rule {}: delta {:.4} ({} retrieved), whole run {:.2}s: {:.2}x top delta's (median of adjacent pairs)\n",
            a.rule, a.delta, a.retrieved, a.seconds, a.paired_ratio_median
        ));
    }
    if let Some(a) = &r.subtrajectory {
        out.push_str(&format!(
            "  --unit subtrajectory: {} retrieved, whole run {:.2}s: {:.2}x top delta's (median of adjacent pairs)\n",
            a.retrieved, a.seconds, a.paired_ratio_median
        ));
    }
    out
}
