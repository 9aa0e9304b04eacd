-- The frames FlowRetrieval compares: each dataset's motion embeddings by one VAE, minus
-- near-static frames (the paper's small-motion filter: largest flow under {{min_flow}} px).
-- Defines `target_frames` and `prior_frames`: (dataset, split, episode_id, step, k_effective, z,
-- mean_magnitude).

-- Target frames: the target dataset's embeddings.
CREATE VIEW target_frames AS
SELECT dataset, split, episode_id, step, k_effective, z, mean_magnitude
FROM embeddings
WHERE model = {{model}} AND dataset = {{target}} AND max_magnitude >= CAST({{min_flow}} AS REAL);

-- Candidates: every prior dataset's embeddings by the same model.
CREATE VIEW prior_frames AS
SELECT dataset, split, episode_id, step, k_effective, z, mean_magnitude
FROM embeddings
WHERE model = {{model}} AND dataset IN ({{priors}}) AND max_magnitude >= CAST({{min_flow}} AS REAL);
