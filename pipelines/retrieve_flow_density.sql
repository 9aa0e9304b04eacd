-- FlowRetrieval with the cut chosen by the density ratio of importance-weighted retrieval (IWR,
-- CoRL 2025): a prior frame is kept where the target's kernel density of motion embeddings
-- exceeds the prior's, p_target(z) / p_prior(z) > 1, and the ratio is its manifest `weight`.
-- Run by `flowret retrieve --delta auto` (the default rule, `--auto-rule density-ratio`).
-- Parameters as in retrieve_flow.sql; {{delta_ppm}} is not used (the rule chooses the cut).
--
-- Both densities are Gaussian kernel estimates with one bandwidth h, so their normalising
-- constants cancel and the ratio is a difference of `log_kernel_density` values:
--   h            Scott's rule on the target frames (`scott_bandwidth`): the spread of the
--                distribution the ratio asks about, at its own sample size.
--   p_target(z)  the mean kernel value over every target frame.
--   p_prior(z)   the mean over a reference sample of the prior: 4,096 frames in expectation,
--                chosen by a hash of their key (`uniform_hash`), so the same on every run and
--                machine. A frame of the sample leaves itself out of its own mean. The sample
--                bounds the cost at N x (targets + 4,096) kernel values (measured in
--                docs/retrieval.md); the estimate's error at that size is far below the
--                ratio's spread between useful and unrelated frames.
-- The kept frames are ranked by distance to their nearest target as in retrieve_flow.sql, so
-- the manifest reads the same way; the summary reports the rule, h, the sample size and the
-- chosen share (its `cut`).
-- Composed of parts as retrieve_flow.sql is.

{{include parts/flow_frames.sql}}

-- The prior's reference sample, numbered in key order: the positions `log_kernel_density`
-- leaves out. Views, not tables: with the sets below read from in-memory tables, DataFusion
-- copied a whole set onto every row of a batch (measured at 10^6 prior frames: past 24 GB).
CREATE VIEW reference AS
SELECT dataset, split, episode_id, step, z,
       CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1
         AS position
FROM prior_frames
WHERE uniform_hash(dataset, split, episode_id, step)
      < 4096.0 / (SELECT CAST(count(*) AS DOUBLE) FROM prior_frames);

CREATE VIEW bandwidth AS
SELECT scott_bandwidth(array_agg(z)) AS h FROM target_frames;

-- One row per prior frame, on disk as in retrieve_flow.sql: the nearest target and the log
-- density ratio.
COPY (
  SELECT arrow_cast(p.dataset, 'Dictionary(Int32, Utf8)') AS dataset,
         arrow_cast(p.split, 'Dictionary(Int32, Utf8)') AS split,
         arrow_cast(p.episode_id, 'Dictionary(Int32, Utf8)') AS episode_id, p.step, p.k_effective,
         nearest_l2_match(p.z, (SELECT array_agg(z ORDER BY dataset, split, episode_id, step)
                                FROM target_frames)) AS m,
         -- The target set in the reverse key order (any fixed order gives the same sum to
         -- rounding): the same expression twice would be computed once and projected as a
         -- column, a copy of the set on every row.
         log_kernel_density(p.z, (SELECT array_agg(z ORDER BY dataset DESC, split DESC,
                                                   episode_id DESC, step DESC)
                                  FROM target_frames), (SELECT h FROM bandwidth))
         - log_kernel_density(p.z, (SELECT array_agg(z ORDER BY position) FROM reference),
                              (SELECT h FROM bandwidth), r.position) AS log_ratio
  FROM prior_frames p
  LEFT JOIN reference r
    ON p.dataset = r.dataset AND p.split = r.split AND p.episode_id = r.episode_id
   AND p.step = r.step
) TO 'scratch://run/scored/' STORED AS PARQUET
OPTIONS ('format.max_row_group_size' '65536');
CREATE EXTERNAL TABLE scored STORED AS PARQUET LOCATION 'scratch://run/scored/';

-- The cut: the frames whose density ratio exceeds 1, all of them ranked.
CREATE VIEW cut AS
SELECT count(*) AS n, count(*) FILTER (WHERE log_ratio > 0) AS kept FROM scored;

CREATE VIEW cut_frames AS
SELECT dataset, split, episode_id, step, k_effective, m['distance'] AS distance,
       m['target'] AS target, exp(log_ratio) AS weight
FROM scored
WHERE log_ratio > 0;

-- N, and the summary's `cut`.
CREATE VIEW reported AS
SELECT (SELECT n FROM cut) AS n_prior,
       'density-ratio' AS cut_rule,
       (SELECT h FROM bandwidth) AS cut_bandwidth,
       (SELECT count(*) FROM reference) AS cut_reference_frames;

{{include parts/manifest_ranked.sql}}
