-- ProprioRetrieval (the paper's baseline): the same top-delta rule as FlowRetrieval over the
-- proprioceptive feature e_t = (state_t, ee_pos_{t+k} - ee_pos_t), the end effector's position
-- change over the flow's window (k = the flows row's k_effective, so both methods retrieve the
-- same windows). Run by `flowret retrieve --method proprio`. Parameters as in
-- retrieve_flow.sql ({{model}} is not used; {{min_flow}} defaults to 0 for this method).
-- Composed of parts as retrieve_flow.sql is.

{{include parts/proprio_frames.sql}}

{{include parts/score_nearest.sql}}

{{include parts/cut_top_delta.sql}}

{{include parts/manifest_ranked.sql}}
