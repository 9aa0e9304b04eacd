-- The manifest of a ranked cut: the target frames, then the kept prior frames by distance.
-- Reads the views a cut defines:
--   target_frames  (dataset, split, episode_id, step, k_effective, ...): the target's frames
--   cut_frames     (dataset, split, episode_id, step, k_effective, distance, target, weight):
--                  the prior frames the cut keeps, `target` the index of the matched target
--                  frame in key order, `weight` the frame's sampling weight (1 for a hard cut)
--   cut            (n, kept): N, and the most retrieved frames ranked (ties beyond it go)
--   reported       one row: `n_prior` (N) and the cut's `cut_*` columns, for the summary
-- Its last statement's rows are the manifest (`schemas/manifest.md`).

-- The joins below are written with the small table first, the side DataFusion builds its hash
-- table from (the target keys, the episodes), so the ranked rows stream past it in order; the
-- planner's row estimates for the ranked rows are far too low, and by them it would build from
-- them instead (measured: 5x the join's time, the output gathered out of order).
SET datafusion.optimizer.join_reordering = false;
-- And the numbered rows stay in the one partition their window gives them: spread round-robin
-- so the joins run in parallel, they would need a merge back into order at the end, which costs
-- more than the joins gain (measured on `flowret bench retrieve`, two cores: the last statement
-- 24 ms faster, ten alternating runs, each faster).
SET datafusion.optimizer.enable_round_robin_repartition = false;

WITH
n_target AS (SELECT count(*) AS n FROM target_frames),
-- The manifest's rows before the numbering: the target frames and the kept prior frames. The
-- keys stay dictionary-encoded (as `scored` stores them) and the role is one byte, so the
-- sort below holds a few bytes of key per row instead of three strings (measured at 10^6 prior
-- frames, 285,044 kept, `flowret bench pipeline`: see docs/scale.md).
candidates AS (
  SELECT CAST(0 AS TINYINT) AS role_order,
         arrow_cast(dataset, 'Dictionary(Int32, Utf8)') AS dataset,
         arrow_cast(split, 'Dictionary(Int32, Utf8)') AS split,
         arrow_cast(episode_id, 'Dictionary(Int32, Utf8)') AS episode_id, step, k_effective,
         CAST(NULL AS REAL) AS distance, CAST(NULL AS INT UNSIGNED) AS target,
         CAST(1.0 AS DOUBLE) AS weight
  FROM target_frames
  UNION ALL
  SELECT CAST(1 AS TINYINT), dataset, split, episode_id, step, k_effective,
         CAST(distance AS REAL), CAST(target AS INT UNSIGNED), CAST(weight AS DOUBLE)
  FROM cut_frames
),
-- One numbering in manifest order: the targets first in key order (their distance is NULL),
-- then the prior frames by distance, ties broken by the frame key, so the cut is deterministic.
-- A single window whose order the joins below keep, so the final ORDER BY costs nothing: no
-- second sort of the manifest's rows. (Numbers are cast to BIGINT where they meet signed ones:
-- row_number() is unsigned, and arithmetic mixing the two runs in DECIMAL.)
numbered AS (
  SELECT *,
         CAST(row_number() OVER (ORDER BY role_order, distance, dataset, split, episode_id, step)
              AS BIGINT) AS position
  FROM candidates
),
-- A retrieved frame's rank is its position after the targets; ties beyond the cut go.
kept_rows AS (
  SELECT * FROM numbered
  WHERE position <= (SELECT n FROM n_target) + (SELECT kept FROM cut)
),
-- The targets' 0-based indices in key order: the order `scored` aggregated them in.
target_keys AS (
  SELECT episode_id, step,
         CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1
           AS target_index
  FROM target_frames
),
-- Each retrieved frame with the target frame it matched (a target's own row matches none).
matched AS (
  SELECT k.*, t.episode_id AS target_episode_id, t.step AS target_step
  FROM target_keys t
  RIGHT JOIN kept_rows k ON CAST(k.target AS BIGINT) = t.target_index
)
-- Join back to the ingested episodes: the episode length (for padding action chunks) and
-- proof the frame exists (its step lies inside an ingested episode). `episodes` has one row per
-- episode where `frames` has one per frame: the same answer from a hundredth of the keys. An
-- outer join, so a frame no episode holds keeps its row with no length, and flowret refuses
-- the manifest naming it rather than dropping the frame unseen. The one `reported` row rides on
-- the episodes, the side the join builds from, so the ranked rows still stream past.
SELECT {{run}} AS run, {{method}} AS method,
       CASE WHEN x.role_order = 0 THEN 'target' ELSE 'retrieved' END AS role,
       x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, e.num_steps AS episode_len, x.distance,
       CASE WHEN x.role_order = 1 THEN x.position - (SELECT n FROM n_target) END AS rank,
       x.target_episode_id, x.target_step, x.weight,
       r.*  -- `reported`: N and the cut, for the summary (not manifest columns)
FROM reported r
CROSS JOIN episodes e
RIGHT JOIN matched x
  ON e.dataset = x.dataset AND e.split = x.split AND e.episode_id = x.episode_id
 AND x.step < e.num_steps
ORDER BY x.position;
