-- Score S(i) = -min_j ||z_i - z_j||: each prior frame's distance to its nearest target frame,
-- one pass of the kernel with the target set packed once. The targets are aggregated in key
-- order, so the match's index names a target frame. Reads `target_frames` and `prior_frames`;
-- defines `scored`: (dataset, split, episode_id, step, k_effective, m), m a struct of
-- `distance` and `target` (the target frame's 0-based index in key order).
--
-- Written once as a table rather than a view: the cut, the threshold and the ranking all read
-- the scores, and a view (or a CTE) would run the kernel again for each. It is the one table
-- of a row per prior frame, so it goes to disk, not memory: `scratch://run/` is a local
-- temporary folder that `flowret retrieve` gives each run and removes after it (under
-- $TMPDIR), and the statements after it stream the file back. Its keys are
-- dictionary-encoded, each batch's few episodes stored once (measured at 10^6 prior frames,
-- `flowret bench pipeline`: the file is 5 MB, and the run's peak memory 211 MB against 293 MB
-- with the table held in memory).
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
