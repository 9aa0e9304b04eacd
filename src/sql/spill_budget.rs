//! A DataFusion memory pool that bounds the operators that can spill, and only them.
//!
//! DataFusion's bounded pools cap every reservation together: a hash table that cannot spill
//! (a join's build side of one row per episode) then fails a query once it outgrows the cap,
//! however small the rest, and the partitions of one sort compete for what is left (one that
//! has just spilled can still be refused its next batch while the others hold the rest).
//! [`SpillBudgetPool`] refuses growth only to consumers that spill when refused (sorts,
//! spilling aggregates), each beyond a fixed budget of its own, and grants the others what
//! they ask, as the default unbounded pool does. A sort of more rows than its budget holds
//! then writes sorted runs to the session's spill folder and merges them, instead of holding
//! every row: what the sorts hold is set by the plan's partitions, not by the rows.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use datafusion::common::{resources_datafusion_err, Result};
use datafusion::execution::disk_manager::{DiskManagerBuilder, DiskManagerMode};
use datafusion::execution::memory_pool::{MemoryLimit, MemoryPool, MemoryReservation};
use datafusion::execution::runtime_env::RuntimeEnvBuilder;
use datafusion::execution::SessionStateBuilder;
use datafusion::prelude::SessionContext;

/// A pool in which each spillable consumer may hold `budget` bytes and the other consumers are
/// not limited (see the module docs).
#[derive(Debug)]
pub struct SpillBudgetPool {
    budget: usize,
    /// Bytes each spillable consumer holds, by consumer id (its reservations split from one
    /// another share the id).
    spillable: Mutex<HashMap<usize, usize>>,
    unspillable: AtomicUsize,
}

impl SpillBudgetPool {
    /// A pool granting each spillable consumer `budget` bytes.
    pub fn new(budget: usize) -> Self {
        Self {
            budget,
            spillable: Mutex::new(HashMap::new()),
            unspillable: AtomicUsize::new(0),
        }
    }

    fn spillable(&self) -> std::sync::MutexGuard<'_, HashMap<usize, usize>> {
        // The map stays consistent whatever panicked while holding it: every update is one
        // insert or remove.
        self.spillable.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl std::fmt::Display for SpillBudgetPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let spillable: usize = self.spillable().values().sum();
        write!(
            f,
            "SpillBudgetPool: spillable {spillable} bytes ({} each at most), unspillable {} bytes",
            self.budget,
            self.unspillable.load(Ordering::Relaxed)
        )
    }
}

impl MemoryPool for SpillBudgetPool {
    fn name(&self) -> &str {
        "SpillBudgetPool"
    }

    fn grow(&self, reservation: &MemoryReservation, additional: usize) {
        let consumer = reservation.consumer();
        if consumer.can_spill() {
            *self.spillable().entry(consumer.id()).or_default() += additional;
        } else {
            self.unspillable.fetch_add(additional, Ordering::Relaxed);
        }
    }

    fn shrink(&self, reservation: &MemoryReservation, shrink: usize) {
        let consumer = reservation.consumer();
        if consumer.can_spill() {
            let mut held = self.spillable();
            if let Some(bytes) = held.get_mut(&consumer.id()) {
                *bytes = bytes.saturating_sub(shrink);
                if *bytes == 0 {
                    held.remove(&consumer.id());
                }
            }
        } else {
            self.unspillable.fetch_sub(shrink, Ordering::Relaxed);
        }
    }

    fn try_grow(&self, reservation: &MemoryReservation, additional: usize) -> Result<()> {
        let consumer = reservation.consumer();
        if !consumer.can_spill() {
            self.unspillable.fetch_add(additional, Ordering::Relaxed);
            return Ok(());
        }
        let mut held = self.spillable();
        let bytes = held.entry(consumer.id()).or_default();
        match bytes.checked_add(additional).filter(|&t| t <= self.budget) {
            Some(total) => {
                *bytes = total;
                Ok(())
            }
            None => Err(resources_datafusion_err!(
                "{} asked for {additional} more bytes; it holds {} of its {} byte budget",
                consumer.name(),
                *bytes,
                self.budget
            )),
        }
    }

    fn reserved(&self) -> usize {
        self.spillable().values().sum::<usize>() + self.unspillable.load(Ordering::Relaxed)
    }

    fn memory_limit(&self) -> MemoryLimit {
        MemoryLimit::Infinite
    }
}

/// `ctx`'s tables, functions and settings on a runtime whose spillable operators share
/// `budget` bytes ([`SpillBudgetPool`]) and spill into `spill_dir` (created if missing; the
/// caller removes it).
pub fn with_spill_budget(
    ctx: &SessionContext,
    spill_dir: PathBuf,
    budget: usize,
) -> Result<SessionContext> {
    std::fs::create_dir_all(&spill_dir).map_err(|e| {
        datafusion::error::DataFusionError::Execution(format!("{}: {e}", spill_dir.display()))
    })?;
    let state = ctx.state();
    let runtime = RuntimeEnvBuilder::from_runtime_env(state.runtime_env())
        .with_memory_pool(Arc::new(SpillBudgetPool::new(budget)))
        .with_disk_manager_builder(
            DiskManagerBuilder::default().with_mode(DiskManagerMode::Directories(vec![spill_dir])),
        )
        .build_arc()?;
    let state = SessionStateBuilder::new_from_existing(state)
        .with_runtime_env(runtime)
        .build();
    Ok(SessionContext::new_with_state(state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{AsArray, RecordBatch, UInt64Array};
    use arrow::datatypes::{DataType, Field, Schema, UInt64Type};
    use datafusion::execution::memory_pool::MemoryConsumer;
    use datafusion::physical_plan::ExecutionPlan;

    #[test]
    fn only_spillable_consumers_are_refused_and_only_beyond_the_budget() {
        let pool: Arc<dyn MemoryPool> = Arc::new(SpillBudgetPool::new(1000));
        let sort = MemoryConsumer::new("sort")
            .with_can_spill(true)
            .register(&pool);
        let table = MemoryConsumer::new("hash table").register(&pool);
        sort.try_grow(600).unwrap();
        sort.try_grow(400).unwrap();
        let err = sort.try_grow(1).unwrap_err().to_string();
        assert!(err.contains("sort asked for 1 more bytes"), "{err}");
        // Another spillable consumer has a budget of its own.
        let other = MemoryConsumer::new("other sort")
            .with_can_spill(true)
            .register(&pool);
        other.try_grow(1000).unwrap();
        assert!(other.try_grow(1).is_err());
        drop(other);
        table.try_grow(1 << 30).unwrap();
        assert_eq!(pool.reserved(), 1000 + (1 << 30));
        sort.shrink(500);
        sort.try_grow(500).unwrap();
        drop(sort);
        drop(table);
        assert_eq!(pool.reserved(), 0);
    }

    fn spill_count(plan: &Arc<dyn ExecutionPlan>) -> usize {
        let own = plan
            .metrics()
            .and_then(|m| m.spill_count())
            .unwrap_or_default();
        own + plan.children().into_iter().map(spill_count).sum::<usize>()
    }

    #[tokio::test]
    async fn a_sort_beyond_the_budget_spills_and_sorts_every_row() {
        let n = 200_000u64;
        // A permutation of 0..n, in batches the sort takes one at a time.
        let values: Vec<u64> = (0..n).map(|i| (i * 7919) % n).collect();
        let schema = Arc::new(Schema::new(vec![Field::new("v", DataType::UInt64, false)]));
        let batches: Vec<RecordBatch> = values
            .chunks(8192)
            .map(|c| {
                RecordBatch::try_new(
                    schema.clone(),
                    vec![Arc::new(UInt64Array::from(c.to_vec()))],
                )
                .unwrap()
            })
            .collect();
        let table = datafusion::datasource::MemTable::try_new(schema, vec![batches]).unwrap();
        let base = SessionContext::new();
        base.register_table("t", Arc::new(table)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let ctx = with_spill_budget(&base, dir.path().join("spill"), 256 << 10).unwrap();
        let df = ctx.sql("SELECT v FROM t ORDER BY v").await.unwrap();
        let plan = df.create_physical_plan().await.unwrap();
        let out = datafusion::physical_plan::collect(plan.clone(), ctx.task_ctx())
            .await
            .unwrap();
        let got: Vec<u64> = out
            .iter()
            .flat_map(|b| b.column(0).as_primitive::<UInt64Type>().values().to_vec())
            .collect();
        assert_eq!(got, (0..n).collect::<Vec<_>>());
        assert!(spill_count(&plan) > 0, "the sort did not spill");
    }
}
