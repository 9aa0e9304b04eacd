-- ProprioRetrieval, k-NN variant: each target frame retrieves the k prior frames whose
-- proprioceptive feature (state_t, ee_pos_{t+k} - ee_pos_t) is nearest its own. Run by
-- `flowret retrieve --method proprio --strategy knn`. Parameters as in retrieve_flow.sql;
-- {{k}} is the neighbours per target frame ({{model}} and {{delta_ppm}} are not used).
-- Composed of parts as retrieve_flow.sql is.

{{include parts/proprio_frames.sql}}

{{include parts/manifest_knn.sql}}
