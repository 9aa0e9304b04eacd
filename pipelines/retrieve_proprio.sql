-- ProprioRetrieval (the paper's baseline): the same top-delta rule as FlowRetrieval over the
-- proprioceptive feature e_t = (state_t, ee_pos_{t+k} - ee_pos_t), the end effector's position
-- change over the flow's window (k = the flows row's k_effective, so both methods retrieve the
-- same windows). Run by `flowret retrieve --method proprio`. Parameters as in
-- retrieve_flow.sql ({{model}} is not used; {{min_flow}} defaults to 0 for this method).

-- One feature per frame that has a flow: state at t, end-effector motion from t to t + k.
CREATE VIEW proprio AS
SELECT f.dataset, f.split, f.episode_id, f.step, fl.k_effective,
       vector_concat(f.state, vector_sub(g.ee_pos, f.ee_pos)) AS z
FROM frames f
JOIN flows fl
  ON fl.dataset = f.dataset AND fl.split = f.split AND fl.episode_id = f.episode_id
 AND fl.step = f.step
JOIN frames g
  ON g.dataset = f.dataset AND g.split = f.split AND g.episode_id = f.episode_id
 AND g.step = f.step + fl.k_effective
WHERE fl.max_magnitude >= CAST({{min_flow}} AS REAL);

CREATE VIEW target_frames AS SELECT * FROM proprio WHERE dataset = {{target}};
CREATE VIEW prior_frames AS SELECT * FROM proprio WHERE dataset IN ({{priors}});

-- Score every prior frame once (a table: the cut, the threshold and the ranking all read it;
-- written to the run's scratch folder with its keys dictionary-encoded, as in
-- retrieve_flow.sql).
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
