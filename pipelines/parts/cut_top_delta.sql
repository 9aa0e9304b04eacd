-- The top-delta cut: the ceil(delta * N) prior frames nearest the target. Reads `scored`;
-- defines the views `parts/manifest_ranked.sql` reads: `cut`, `cut_frames` and `reported`.

-- N, and how many are kept: ceil(delta * N), in integers.
CREATE VIEW cut AS
SELECT count(*) AS n, (count(*) * {{delta_ppm}} + 999999) / 1000000 AS kept FROM scored;

-- The paper's threshold eta: the kept-th smallest distance (an exact selection in linear time).
CREATE VIEW threshold AS
SELECT kth_smallest(m['distance'], (SELECT kept FROM cut)) AS eta FROM scored;

-- The prior frames at or under eta: no farther frame can rank before them, so only these need
-- sorting (ties at eta beyond the kept-th rank are cut by the numbering).
CREATE VIEW cut_frames AS
SELECT dataset, split, episode_id, step, k_effective, m['distance'] AS distance,
       m['target'] AS target, CAST(1.0 AS DOUBLE) AS weight
FROM scored
WHERE m['distance'] <= (SELECT eta FROM threshold);

-- N, for the summary (the cut itself is the summary's `delta`).
CREATE VIEW reported AS SELECT n AS n_prior FROM cut;
