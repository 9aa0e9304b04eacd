-- FlowRetrieval (Lin et al., CoRL 2024): retrieve the prior frames whose motion is closest to
-- the target demos'. Run by `flowret retrieve --method flow` (the default); copy and edit it,
-- then run yours with `--sql FILE`.
--
-- Parameters, bound by `flowret retrieve` as SQL literals before the text is parsed:
--   {{run}} {{method}}          the run name and method label written into every row
--   {{model}}                   the VAE whose embeddings are compared (default: the latest)
--   {{target}} {{priors}}       the target dataset; the prior datasets, a comma-separated list
--   {{delta_ppm}}               delta in parts per million (0.35 -> 350000): the top
--                               ceil(delta * N) prior frames are kept, in exact integer arithmetic
--   {{min_flow}}                small-motion filter: frames whose largest flow is under this many
--                               px are neither targets nor candidates (0 turns it off)
--   {{k}}                       neighbours per target frame (the knn strategy only)
--
-- The last statement's rows are the manifest; `flowret retrieve` checks them against
-- `schemas/manifest.md` and writes `retrievals/<run>/manifest.parquet`. An extra `n_prior`
-- column, if present, gives the summary its N (else flowret counts `prior_frames` again).

-- Target frames: the target dataset's embeddings, minus near-static frames.
CREATE VIEW target_frames AS
SELECT dataset, split, episode_id, step, k_effective, z
FROM embeddings
WHERE model = {{model}} AND dataset = {{target}} AND max_magnitude >= CAST({{min_flow}} AS REAL);

-- Candidates: every prior dataset's embeddings by the same model, minus near-static frames.
CREATE VIEW prior_frames AS
SELECT dataset, split, episode_id, step, k_effective, z
FROM embeddings
WHERE model = {{model}} AND dataset IN ({{priors}}) AND max_magnitude >= CAST({{min_flow}} AS REAL);

-- Score S(i) = -min_j ||z_i - z_j||: one pass of the kernel, the target set packed once. The
-- targets are aggregated in key order, so the match's index names a target frame. Written once
-- as a table rather than a view: the cut, the threshold and the ranking below all read the
-- scores, and a view (or a CTE) would run the kernel again for each. It is the one table of a
-- row per prior frame, so it goes to disk, not memory: `scratch://run/` is a local temporary
-- folder that `flowret retrieve` gives each run and removes after it (under $TMPDIR), and the
-- statements below stream the file back. Its keys are dictionary-encoded, each batch's few
-- episodes stored once (measured at 10^6 prior frames, `flowret bench pipeline`: the file is
-- 5 MB, and the run's peak memory 211 MB against 293 MB with the table held in memory).
COPY (
  SELECT arrow_cast(dataset, 'Dictionary(Int32, Utf8)') AS dataset,
         arrow_cast(split, 'Dictionary(Int32, Utf8)') AS split,
         arrow_cast(episode_id, 'Dictionary(Int32, Utf8)') AS episode_id, step, k_effective,
         nearest_l2_match(z, (SELECT array_agg(z ORDER BY dataset, split, episode_id, step)
                              FROM target_frames)) AS m
  FROM prior_frames
) TO 'scratch://run/scored/' STORED AS PARQUET
OPTIONS ('format.max_row_group_size' '65536');
CREATE EXTERNAL TABLE scored STORED AS PARQUET LOCATION 'scratch://run/scored/';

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
-- N, and how many are kept: ceil(delta * N), in integers.
cut AS (
  SELECT count(*) AS n, (count(*) * {{delta_ppm}} + 999999) / 1000000 AS kept FROM scored
),
-- The paper's threshold eta: the kept-th smallest distance (an exact selection in linear time).
threshold AS (
  SELECT kth_smallest(m['distance'], (SELECT kept FROM cut)) AS eta FROM scored
),
n_target AS (SELECT count(*) AS n FROM target_frames),
-- The manifest's rows before the cut: the target frames, and the prior frames at or under
-- eta (no farther frame can rank before them, so only these need sorting).
candidates AS (
  SELECT 0 AS role_order, dataset, split, episode_id, step, k_effective,
         CAST(NULL AS REAL) AS distance, CAST(NULL AS INT UNSIGNED) AS target
  FROM target_frames
  UNION ALL
  SELECT 1, dataset, split, episode_id, step, k_effective, m['distance'], m['target']
  FROM scored
  WHERE m['distance'] <= (SELECT eta FROM threshold)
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
-- A retrieved frame's rank is its position after the targets; ties at eta beyond the cut go.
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
-- the manifest naming it rather than dropping the frame unseen.
SELECT {{run}} AS run, {{method}} AS method,
       CASE WHEN x.role_order = 0 THEN 'target' ELSE 'retrieved' END AS role,
       x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, e.num_steps AS episode_len, x.distance,
       CASE WHEN x.role_order = 1 THEN x.position - (SELECT n FROM n_target) END AS rank,
       x.target_episode_id, x.target_step,
       (SELECT n FROM cut) AS n_prior  -- N, for the summary (not a manifest column)
FROM episodes e
RIGHT JOIN matched x
  ON e.dataset = x.dataset AND e.split = x.split AND e.episode_id = x.episode_id
 AND x.step < e.num_steps
ORDER BY x.position;
