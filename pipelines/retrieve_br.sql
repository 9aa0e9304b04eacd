-- Behavior Retrieval (Du et al., RSS 2023), the paper's baseline: a VAE over (image, action)
-- pairs (`flowret train-vae --input image-action`), every frame embedded as concat(mu, action);
-- a prior frame's score is minus its distance to the nearest target frame, min-max normalised
-- over the prior, and the frames at or above an absolute cut are kept. Run by
-- `flowret retrieve --method br`. Parameters as in retrieve_flow.sql ({{model}}: an
-- image-action model; {{min_flow}} defaults to 0 for this method), plus:
--   {{threshold_ppm}}  the cut on the normalised score in parts per million (0.85 -> 850000)
-- ({{delta_ppm}} is not used: the cut, not a share, decides how much is kept.) The flows table
-- gives each frame its window [t, t + k], so every method retrieves the same transitions.

-- One feature per frame that has a flow: the image-action embedding, then the action itself.
CREATE VIEW br AS
SELECT e.dataset, e.split, e.episode_id, e.step, fl.k_effective,
       vector_concat(e.z, f.action) AS z
FROM embeddings e
JOIN frames f
  ON f.dataset = e.dataset AND f.split = e.split AND f.episode_id = e.episode_id
 AND f.step = e.step
JOIN flows fl
  ON fl.dataset = e.dataset AND fl.split = e.split AND fl.episode_id = e.episode_id
 AND fl.step = e.step
WHERE e.model = {{model}} AND fl.max_magnitude >= CAST({{min_flow}} AS REAL);

CREATE VIEW target_frames AS SELECT * FROM br WHERE dataset = {{target}};
CREATE VIEW prior_frames AS SELECT * FROM br WHERE dataset IN ({{priors}});

WITH
scored AS (
  SELECT dataset, split, episode_id, step, k_effective,
         nearest_l2_match(z, (SELECT array_agg(z ORDER BY dataset, split, episode_id, step)
                              FROM target_frames)) AS m
  FROM prior_frames
),
-- The rank orders the kept frames; lo and hi are the prior's distance range, the min-max
-- normalisation's bounds.
ranked AS (
  SELECT *,
         row_number() OVER (ORDER BY m['distance'], dataset, split, episode_id, step) AS rank,
         min(m['distance']) OVER () AS lo,
         max(m['distance']) OVER () AS hi,
         count(*) OVER () AS n
  FROM scored
),
target_keys AS (
  SELECT episode_id, step,
         CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1
           AS target_index
  FROM target_frames
),
retrieved AS (
  SELECT r.*, t.episode_id AS target_episode_id, t.step AS target_step
  FROM ranked r JOIN target_keys t ON r.m['target'] = t.target_index
  -- normalised score (hi - d) / (hi - lo) >= threshold, without a division (all kept when
  -- every distance is the same)
  WHERE (CAST(r.hi AS DOUBLE) - CAST(r.m['distance'] AS DOUBLE)) * 1000000
        >= CAST({{threshold_ppm}} AS DOUBLE) * (CAST(r.hi AS DOUBLE) - CAST(r.lo AS DOUBLE))
),
rows AS (
  SELECT 'retrieved' AS role, dataset, split, episode_id, step, k_effective,
         m['distance'] AS distance, rank, target_episode_id, target_step, n
  FROM retrieved
  UNION ALL
  SELECT 'target', dataset, split, episode_id, step, k_effective, NULL, NULL, NULL, NULL, NULL
  FROM target_frames
)
-- Join back to the ingested episodes for the episode length, as retrieve_flow.sql does (a
-- frame no episode holds fails the run).
SELECT {{run}} AS run, {{method}} AS method, x.role, x.dataset, x.split, x.episode_id, x.step,
       x.step + x.k_effective AS window_end, e.num_steps AS episode_len, x.distance, x.rank,
       x.target_episode_id, x.target_step,
       x.n AS n_prior  -- N, for the summary (not a manifest column)
FROM episodes e
RIGHT JOIN rows x
  ON e.dataset = x.dataset AND e.split = x.split AND e.episode_id = x.episode_id
 AND x.step < e.num_steps
ORDER BY x.role DESC, x.rank, x.dataset, x.split, x.episode_id, x.step;
