-- FlowRetrieval, k-NN variant (the paper's appendix): each target frame retrieves its k nearest
-- prior frames, so the retrieved set follows the target trajectory evenly (the paper found it
-- 8 to 15 points worse than the global top delta). Run by `flowret retrieve --strategy knn`.
-- Parameters as in retrieve_flow.sql; {{k}} is the neighbours per target frame, {{delta_ppm}}
-- is not used.
-- Composed of parts as retrieve_flow.sql is.

{{include parts/flow_frames.sql}}

{{include parts/manifest_knn.sql}}
