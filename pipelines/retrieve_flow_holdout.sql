-- FlowRetrieval with the cut set by the target's own held-out demos: each target frame is
-- scored against the other target demos as a prior frame is against all of them (the distance
-- to its nearest target frame of another episode), and eta is the distance within which 90% of
-- those held-out frames fall. A prior frame moving like the target's demos is then kept with
-- about that probability, and the rest of the prior only as far as it comes as near.
-- Run by `flowret retrieve --delta auto --auto-rule holdout`. Parameters as in
-- retrieve_flow.sql; {{delta_ppm}} is not used (the rule chooses the cut). The target needs
-- frames in at least two episodes (with one, nothing is held out and eta is NULL: flowret
-- refuses the run).

CREATE VIEW target_frames AS
SELECT dataset, split, episode_id, step, k_effective, z
FROM embeddings
WHERE model = {{model}} AND dataset = {{target}} AND max_magnitude >= CAST({{min_flow}} AS REAL);

CREATE VIEW prior_frames AS
SELECT dataset, split, episode_id, step, k_effective, z
FROM embeddings
WHERE model = {{model}} AND dataset IN ({{priors}}) AND max_magnitude >= CAST({{min_flow}} AS REAL);

-- The recall the cut aims at on frames distributed like the target's, in parts per million.
CREATE VIEW recall AS SELECT 900000 AS ppm;

-- Each target frame's distance to the nearest frame of another target episode (targets number
-- in the thousands: the pairs are read once).
CREATE TABLE held_out AS
SELECT a.dataset, a.split, a.episode_id, a.step, min(l2_distance(a.z, b.z)) AS distance
FROM target_frames a
JOIN target_frames b
  ON a.dataset <> b.dataset OR a.split <> b.split OR a.episode_id <> b.episode_id
GROUP BY a.dataset, a.split, a.episode_id, a.step;

-- eta: the ceil(recall * n)-th smallest held-out distance, in integers.
CREATE TABLE threshold AS
SELECT kth_smallest(distance, (SELECT (count(*) * (SELECT ppm FROM recall) + 999999) / 1000000
                               FROM held_out)) AS eta,
       count(*) AS n_held_out
FROM held_out;

-- One row per prior frame, on disk, as in retrieve_flow.sql.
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

SET datafusion.optimizer.join_reordering = false;
SET datafusion.optimizer.enable_round_robin_repartition = false;

WITH
cut AS (SELECT count(*) AS n FROM scored),
n_target AS (SELECT count(*) AS n FROM target_frames),
candidates AS (
  SELECT 0 AS role_order, dataset, split, episode_id, step, k_effective,
         CAST(NULL AS REAL) AS distance, CAST(NULL AS INT UNSIGNED) AS target
  FROM target_frames
  UNION ALL
  SELECT 1, dataset, split, episode_id, step, k_effective, m['distance'], m['target']
  FROM scored
  WHERE m['distance'] <= (SELECT eta FROM threshold)
),
numbered AS (
  SELECT *,
         CAST(row_number() OVER (ORDER BY role_order, distance, dataset, split, episode_id, step)
              AS BIGINT) AS position
  FROM candidates
),
target_keys AS (
  SELECT episode_id, step,
         CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1
           AS target_index
  FROM target_frames
),
matched AS (
  SELECT k.*, t.episode_id AS target_episode_id, t.step AS target_step
  FROM target_keys t
  RIGHT JOIN numbered k ON CAST(k.target AS BIGINT) = t.target_index
)
SELECT {{run}} AS run, {{method}} AS method,
       CASE WHEN x.role_order = 0 THEN 'target' ELSE 'retrieved' END AS role,
       x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, e.num_steps AS episode_len, x.distance,
       CASE WHEN x.role_order = 1 THEN x.position - (SELECT n FROM n_target) END AS rank,
       x.target_episode_id, x.target_step,
       (SELECT n FROM cut) AS n_prior,
       -- The summary's `cut` (not manifest columns).
       'holdout' AS cut_rule,
       (SELECT eta FROM threshold) AS cut_eta,
       (SELECT n_held_out FROM threshold) AS cut_held_out_frames,
       (SELECT ppm FROM recall) / 1e6 AS cut_recall
FROM episodes e
RIGHT JOIN matched x
  ON e.dataset = x.dataset AND e.split = x.split AND e.episode_id = x.episode_id
 AND x.step < e.num_steps
ORDER BY x.position;
