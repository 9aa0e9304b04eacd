-- The frames ProprioRetrieval compares: one feature per frame that has a flow, the state at t
-- and the end effector's motion from t to t + k (k = the flows row's k_effective, so both
-- methods retrieve the same windows).
-- Defines `target_frames` and `prior_frames`: (dataset, split, episode_id, step, k_effective, z).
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
