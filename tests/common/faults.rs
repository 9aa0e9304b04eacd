//! The fault plans the storage-fault tests run every stage under, and how they read a run's
//! outcome.

/// Runs of one stage before a fault test gives up on it finishing: at the plans' shares a run
/// finishes more often than not, so 30 in a row that stop mean the stage cannot make progress.
pub const MAX_RUNS: u64 = 30;

/// The plans (`FLOWRET_STORE_FAULTS` without its seed): a store that misbehaves now and then,
/// refusing, cutting short and delaying (1 ms) a few requests of every kind (the retries ride
/// it out); one that refuses or cuts short 20% of its requests (one request in 625 fails all
/// four tries, so a run of a few hundred requests now and then stops and is resumed); and one that goes down for good after a number of
/// requests that doubles run by run (`down_after`, 4 << run), stopping runs part-way until one
/// finishes.
pub const PLANS: [&str; 3] = [
    "fail=0.04,cut=0.04,delay=0.04,delay_ms=1",
    "fail=0.1,cut=0.1,delay=0.1,delay_ms=1",
    "down_after=",
];

/// The whole plan of run `attempt` of a stage under `faults`, one of [`PLANS`].
pub fn plan_for(faults: &str, seed: u64, attempt: u64) -> String {
    match faults.strip_suffix('=') {
        Some(key) => format!("seed={seed},{key}={}", 4u64 << attempt),
        None => format!("seed={seed},{faults}"),
    }
}

/// The units any `units_failed` count in a JSON document adds up to.
pub fn units_failed(v: &serde_json::Value) -> u64 {
    match v {
        serde_json::Value::Object(m) => m
            .iter()
            .map(|(k, v)| match (k.as_str(), v.as_u64()) {
                ("units_failed", Some(n)) => n,
                _ => units_failed(v),
            })
            .sum(),
        serde_json::Value::Array(a) => a.iter().map(units_failed).sum(),
        _ => 0,
    }
}
