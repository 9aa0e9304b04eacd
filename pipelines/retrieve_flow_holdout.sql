-- FlowRetrieval with the cut set by the target's own held-out demos: each target frame is
-- scored against the other target demos as a prior frame is against all of them (the distance
-- to its nearest target frame of another episode), and eta is the distance within which 90% of
-- those held-out frames fall. A prior frame moving like the target's demos is then kept with
-- about that probability, and the rest of the prior only as far as it comes as near.
-- Run by `flowret retrieve --delta auto --auto-rule holdout`. Parameters as in
-- retrieve_flow.sql; {{delta_ppm}} is not used (the rule chooses the cut). The target needs
-- frames in at least two episodes (with one, nothing is held out and eta is NULL: flowret
-- refuses the run).
-- Composed of parts as retrieve_flow.sql is.

{{include parts/flow_frames.sql}}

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

{{include parts/score_nearest.sql}}

-- The cut: every prior frame at or under eta, all of them ranked.
CREATE VIEW cut_frames AS
SELECT dataset, split, episode_id, step, k_effective, m['distance'] AS distance,
       m['target'] AS target, CAST(1.0 AS DOUBLE) AS weight
FROM scored
WHERE m['distance'] <= (SELECT eta FROM threshold);

CREATE VIEW cut AS
SELECT (SELECT count(*) FROM scored) AS n, (SELECT count(*) FROM cut_frames) AS kept;

-- N, and the summary's `cut`.
CREATE VIEW reported AS
SELECT (SELECT n FROM cut) AS n_prior,
       'holdout' AS cut_rule,
       (SELECT eta FROM threshold) AS cut_eta,
       (SELECT n_held_out FROM threshold) AS cut_held_out_frames,
       (SELECT ppm FROM recall) / 1e6 AS cut_recall;

{{include parts/manifest_ranked.sql}}
