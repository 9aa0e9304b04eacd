-- The manifest of a k-NN retrieval: each target frame's k nearest prior frames, a prior frame
-- near several target frames retrieved once at its smallest distance. Reads `target_frames`
-- and `prior_frames` (dataset, split, episode_id, step, k_effective, z); its last statement's
-- rows are the manifest (`schemas/manifest.md`).

WITH
nn AS (
  -- Both queries ordered by the frame key: among equally near frames the earlier row wins,
  -- so the order makes the result deterministic.
  SELECT * FROM knn('SELECT dataset, split, episode_id, step, k_effective, z FROM prior_frames
                     ORDER BY dataset, split, episode_id, step',
                    'SELECT episode_id, step, z FROM target_frames
                     ORDER BY dataset, split, episode_id, step', {{k}})
),
-- A prior frame near several target frames is retrieved once, at its smallest distance.
best AS (
  SELECT prior_dataset AS dataset, prior_split AS split, prior_episode_id AS episode_id,
         prior_step AS step, prior_k_effective AS k_effective, min(distance) AS distance,
         first_value(target_episode_id ORDER BY distance, target_episode_id, target_step)
           AS target_episode_id,
         first_value(target_step ORDER BY distance, target_episode_id, target_step) AS target_step
  FROM nn
  GROUP BY prior_dataset, prior_split, prior_episode_id, prior_step, prior_k_effective
),
rows AS (
  SELECT 'retrieved' AS role, dataset, split, episode_id, step, k_effective, distance,
         row_number() OVER (ORDER BY distance, dataset, split, episode_id, step) AS rank,
         target_episode_id, target_step
  FROM best
  UNION ALL
  SELECT 'target', dataset, split, episode_id, step, k_effective, NULL, NULL, NULL, NULL
  FROM target_frames
)
-- Join back to the ingested episodes for the episode length, as retrieve_flow.sql does (a
-- frame no episode holds fails the run).
SELECT {{run}} AS run, {{method}} AS method, x.role, x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, e.num_steps AS episode_len, x.distance, x.rank,
       x.target_episode_id, x.target_step
FROM episodes e
RIGHT JOIN rows x
  ON e.dataset = x.dataset AND e.split = x.split AND e.episode_id = x.episode_id
 AND x.step < e.num_steps
ORDER BY x.role DESC, x.rank, x.dataset, x.split, x.episode_id, x.step;
