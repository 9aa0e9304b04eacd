-- Sub-trajectory FlowRetrieval (after STRAP, Memmel et al., ICLR 2025): the target demos are
-- cut into segments where their motion slows, each segment is matched inside every prior
-- episode by subsequence dynamic time warping over the frames' motion embeddings (any start,
-- any end: `best_dtw_window`), and a prior frame's distance is the cost of the best match
-- whose window holds it. The top ceil(delta * N) prior frames by that distance are kept, as
-- FlowRetrieval keeps them by their nearest target frame; frames no match holds rank last.
-- Run by `flowret retrieve --unit subtrajectory`. Parameters as in retrieve_flow.sql.
--
-- The segments: a target demo is cut at each frame whose speed (the flow's mean magnitude,
-- averaged over the five frames around it) is the least within four frames either side and
-- under half the demo's median speed, the pauses between a motion's phases; a segment runs
-- from a cut (or the demo's first frame) to the frame before the next. Two cuts are at least
-- five frames apart unless their speeds tie exactly, so a segment but a demo's first has five
-- frames or more.
-- Composed of parts as retrieve_flow.sql is.

{{include parts/flow_frames.sql}}

-- Each target frame's smoothed speed and its 0-based index in key order (the index `scored`
-- names a target frame by, as `nearest_l2_match` does).
CREATE VIEW target_speed AS
SELECT dataset, split, episode_id, step, z,
       avg(mean_magnitude) OVER (PARTITION BY dataset, split, episode_id ORDER BY step
                                 ROWS BETWEEN 2 PRECEDING AND 2 FOLLOWING) AS speed,
       CAST(row_number() OVER (ORDER BY dataset, split, episode_id, step) AS BIGINT) - 1
         AS target_index
FROM target_frames;

CREATE VIEW target_cuts AS
SELECT s.*,
       CASE WHEN s.speed <= min(s.speed) OVER (PARTITION BY s.dataset, s.split, s.episode_id
                                               ORDER BY s.step
                                               ROWS BETWEEN 4 PRECEDING AND 4 FOLLOWING)
             AND s.speed < 0.5 * d.median_speed
            THEN 1 ELSE 0 END AS cut
FROM target_speed s
JOIN (SELECT dataset, split, episode_id, median(speed) AS median_speed
      FROM target_speed GROUP BY dataset, split, episode_id) d
  ON s.dataset = d.dataset AND s.split = d.split AND s.episode_id = d.episode_id;

-- One row per segment: its frames' embeddings in order, and its first frame's target index.
CREATE TABLE segments AS
SELECT dataset, split, episode_id, segment, min(target_index) AS target, count(*) AS frames,
       array_agg(z ORDER BY step) AS zs
FROM (SELECT *, sum(cut) OVER (PARTITION BY dataset, split, episode_id ORDER BY step
                               ROWS UNBOUNDED PRECEDING) AS segment
      FROM target_cuts)
GROUP BY dataset, split, episode_id, segment;

-- Each prior frame's distance: the cost of the cheapest segment window that holds it (ties to
-- the earlier segment), or infinity when none does, in the shape `parts/score_nearest.sql`
-- gives `scored`. One row per prior episode goes through `best_dtw_window`, which matches
-- every segment inside it and hands back one element per frame, aligned with the episode's
-- `array_agg(step)`; the three lists unnest side by side into one row per frame.
COPY (
  SELECT arrow_cast(dataset, 'Dictionary(Int32, Utf8)') AS dataset,
         arrow_cast(split, 'Dictionary(Int32, Utf8)') AS split,
         arrow_cast(episode_id, 'Dictionary(Int32, Utf8)') AS episode_id, step, k_effective,
         named_struct('distance', CAST(coalesce(b['cost'], CAST('Infinity' AS REAL)) AS REAL),
                      'target', CAST(array_element((SELECT array_agg(target ORDER BY target)
                                                    FROM segments), b['query'] + 1)
                                     AS INT UNSIGNED)) AS m
  FROM (
    SELECT dataset, split, episode_id, unnest(steps) AS step, unnest(ks) AS k_effective,
           unnest(best_dtw_window(steps, zs, (SELECT array_agg(zs ORDER BY target)
                                              FROM segments))) AS b
    FROM (SELECT dataset, split, episode_id, array_agg(step) AS steps,
                 array_agg(k_effective) AS ks, array_agg(z) AS zs
          FROM prior_frames
          GROUP BY dataset, split, episode_id)
  )
) TO 'scratch://run/scored/' STORED AS PARQUET
OPTIONS ('format.max_row_group_size' '65536');
CREATE EXTERNAL TABLE scored STORED AS PARQUET LOCATION 'scratch://run/scored/';

{{include parts/cut_top_delta.sql}}

{{include parts/manifest_ranked.sql}}
