//! `--shard i/n`: which of n workers this process is, from the flag or from the scheduler's
//! environment (a Kubernetes Indexed Job or a SLURM job array).

use std::str::FromStr;

/// This worker's share of the units: those whose index in the sorted unit list is `index`
/// modulo `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpec {
    pub index: u32,
    pub count: u32,
}

/// Errors in a shard specification, naming where it came from.
#[derive(Debug, thiserror::Error)]
#[error("invalid shard {value:?} from {origin}: {problem}")]
pub struct ShardError {
    value: String,
    origin: String,
    problem: String,
}

impl Default for ShardSpec {
    fn default() -> Self {
        ShardSpec { index: 0, count: 1 }
    }
}

impl FromStr for ShardSpec {
    type Err = ShardError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |problem: &str| ShardError {
            value: s.into(),
            origin: "--shard".into(),
            problem: problem.into(),
        };
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| err("expected i/n, e.g. 0/4"))?;
        let index: u32 = i.trim().parse().map_err(|_| err("i is not a number"))?;
        let count: u32 = n.trim().parse().map_err(|_| err("n is not a number"))?;
        ShardSpec::new(index, count).map_err(|p| err(&p))
    }
}

impl ShardSpec {
    /// Worker `index` of `count`.
    pub fn new(index: u32, count: u32) -> Result<Self, String> {
        if count == 0 {
            return Err("n must be at least 1".into());
        }
        if index >= count {
            return Err(format!("i must be below n ({index} >= {count})"));
        }
        Ok(ShardSpec { index, count })
    }

    /// The shard from the flag if given, else from `JOB_COMPLETION_INDEX` /
    /// `JOB_COMPLETION_COUNT` (Kubernetes Indexed Job) or `SLURM_ARRAY_TASK_ID` /
    /// `SLURM_ARRAY_TASK_COUNT` (offset by `SLURM_ARRAY_TASK_MIN`, since SLURM arrays need not
    /// start at 0), else the whole job.
    pub fn resolve(
        flag: Option<&str>,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<Self, ShardError> {
        if let Some(f) = flag {
            return f.parse();
        }
        let pairs = [
            ("JOB_COMPLETION_INDEX", "JOB_COMPLETION_COUNT", None),
            (
                "SLURM_ARRAY_TASK_ID",
                "SLURM_ARRAY_TASK_COUNT",
                Some("SLURM_ARRAY_TASK_MIN"),
            ),
        ];
        for (idx_var, count_var, min_var) in pairs {
            let (i, n) = match (env(idx_var), env(count_var)) {
                (Some(i), Some(n)) => (i, n),
                (None, None) => continue,
                // A worker that knows its index but not how many there are cannot tell which
                // units are its own; running every unit would redo the other workers' work.
                (Some(i), None) => {
                    return Err(ShardError {
                        value: i,
                        origin: idx_var.into(),
                        problem: format!(
                            "{count_var} is not set, so this worker cannot tell its share; set it to the number of workers (a Kubernetes Indexed Job's `completions`) or pass --shard i/n"
                        ),
                    })
                }
                (None, Some(n)) => {
                    return Err(ShardError {
                        value: n,
                        origin: count_var.into(),
                        problem: format!("{idx_var} is not set, so this worker does not know which worker it is"),
                    })
                }
            };
            let origin = format!("{idx_var}/{count_var}");
            let err = |problem: String| ShardError {
                value: format!("{i}/{n}"),
                origin: origin.clone(),
                problem,
            };
            let i: i64 = i
                .trim()
                .parse()
                .map_err(|_| err("index is not a number".into()))?;
            let n: u32 = n
                .trim()
                .parse()
                .map_err(|_| err("count is not a number".into()))?;
            let min: i64 = match min_var.and_then(&env) {
                Some(m) => m
                    .trim()
                    .parse()
                    .map_err(|_| err(format!("{} is not a number", min_var.unwrap_or(""))))?,
                None => 0,
            };
            let index = u32::try_from(i - min)
                .map_err(|_| err("index below the array's first index".into()))?;
            return ShardSpec::new(index, n).map_err(err);
        }
        Ok(ShardSpec::default())
    }

    /// True when the unit at `position` of the sorted unit list belongs to this worker.
    pub fn owns(&self, position: usize) -> bool {
        position as u64 % self.count as u64 == self.index as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn flag_then_kubernetes_then_slurm() {
        assert_eq!(
            ShardSpec::resolve(Some("1/3"), env(&[])).unwrap(),
            ShardSpec { index: 1, count: 3 }
        );
        let k8s = env(&[("JOB_COMPLETION_INDEX", "2"), ("JOB_COMPLETION_COUNT", "4")]);
        assert_eq!(
            ShardSpec::resolve(None, k8s).unwrap(),
            ShardSpec { index: 2, count: 4 }
        );
        let slurm = env(&[
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "3"),
        ]);
        assert_eq!(
            ShardSpec::resolve(None, slurm).unwrap(),
            ShardSpec { index: 2, count: 4 }
        );
        assert_eq!(
            ShardSpec::resolve(None, env(&[])).unwrap(),
            ShardSpec::default()
        );
        assert!(ShardSpec::resolve(Some("2/2"), env(&[])).is_err());
        assert!(ShardSpec::resolve(Some("x"), env(&[]))
            .unwrap_err()
            .to_string()
            .contains("--shard"));
        let owned: Vec<usize> = (0..7)
            .filter(|p| ShardSpec { index: 1, count: 3 }.owns(*p))
            .collect();
        assert_eq!(owned, vec![1, 4]);
    }

    #[test]
    fn an_index_without_a_count_is_an_error_not_the_whole_job() {
        // Kubernetes sets only JOB_COMPLETION_INDEX; the count must be passed explicitly.
        let err = ShardSpec::resolve(None, env(&[("JOB_COMPLETION_INDEX", "3")])).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("JOB_COMPLETION_COUNT is not set"), "{msg}");
        assert!(msg.contains("--shard"), "{msg}");
        let err = ShardSpec::resolve(None, env(&[("SLURM_ARRAY_TASK_COUNT", "4")])).unwrap_err();
        assert!(
            err.to_string().contains("SLURM_ARRAY_TASK_ID is not set"),
            "{err}"
        );
        // The flag still wins over a half-set environment.
        assert_eq!(
            ShardSpec::resolve(Some("0/2"), env(&[("JOB_COMPLETION_INDEX", "3")])).unwrap(),
            ShardSpec { index: 0, count: 2 }
        );
    }
}
