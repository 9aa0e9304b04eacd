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
-- sort below carries a few bytes of each row's key strings instead of the strings.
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
-- Each episode's first frame's place among all frames in key order (dataset, split,
-- episode_id); with a frame's step, the frame's own place, the ordinal of the key below. One
-- row per episode, where `frames` has one per frame.
episode_starts AS (
  SELECT dataset, split, episode_id, num_steps,
         CAST(sum(num_steps) OVER (ORDER BY dataset, split, episode_id
                                   ROWS BETWEEN UNBOUNDED PRECEDING AND CURRENT ROW) AS BIGINT)
           - CAST(num_steps AS BIGINT) AS first_frame
  FROM episodes
),
-- Join to the ingested episodes: the episode length (for padding action chunks), proof the
-- frame exists (its step lies inside an ingested episode), and the frame's ordinal. An outer
-- join, so a frame no episode holds keeps its row with no length (and no key: it is numbered
-- last), and flowret refuses the manifest naming it rather than dropping the frame unseen.
placed AS (
  SELECT c.*, s.num_steps AS episode_len,
         manifest_order_key(c.role_order, c.distance, s.first_frame + CAST(c.step AS BIGINT))
           AS order_key
  FROM episode_starts s
  RIGHT JOIN candidates c
    ON s.dataset = c.dataset AND s.split = c.split AND s.episode_id = c.episode_id
   AND c.step < s.num_steps
),
-- One numbering in manifest order: the targets first in key order (their distance is NULL),
-- then the prior frames by distance, ties broken by the frame key, so the cut is deterministic.
-- `manifest_order_key` packs that order (role, distance, the frame's ordinal) into one integer:
-- the sort compares 8 bytes a row instead of the key strings. A single window whose order the
-- joins below keep, so the final ORDER BY costs nothing: no second sort of the manifest's rows.
-- (Numbers are cast to BIGINT where they meet signed ones: row_number() is unsigned, and
-- arithmetic mixing the two runs in DECIMAL.)
numbered AS (
  SELECT *, CAST(row_number() OVER (ORDER BY order_key) AS BIGINT) AS position
  FROM placed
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
),
-- The one `reported` row once per role, so every row finds it by a key the join hashes: a
-- join on no key does not keep the rows' order, and this one builds from the two rows while the
-- ranked rows stream past.
reported_by_role AS (
  SELECT r.*, v.role_order AS reported_role
  FROM reported r
  CROSS JOIN (VALUES (CAST(0 AS TINYINT)), (CAST(1 AS TINYINT))) v(role_order)
)
SELECT {{run}} AS run, {{method}} AS method,
       CASE WHEN x.role_order = 0 THEN 'target' ELSE 'retrieved' END AS role,
       x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, x.episode_len, x.distance,
       CASE WHEN x.role_order = 1 THEN x.position - (SELECT n FROM n_target) END AS rank,
       x.target_episode_id, x.target_step, x.weight,
       r.* EXCLUDE (reported_role)  -- `reported`: N and the cut, for the summary (not manifest columns)
FROM reported_by_role r
RIGHT JOIN matched x ON r.reported_role = x.role_order
ORDER BY x.position;
