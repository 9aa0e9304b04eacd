-- FlowRetrieval (Lin et al., CoRL 2024): retrieve the prior frames whose motion is closest to
-- the target demos'. Run by `flowret retrieve --method flow` (the default); copy and edit it,
-- then run yours with `--sql FILE`.
--
-- Parameters, bound by `flowret retrieve` as SQL literals before the text is parsed:
--   {{run}} {{method}}          the run name and method label written into every row
--   {{model}}                   the VAE whose embeddings are compared (default: the latest)
--   {{target}} {{priors}}       the target dataset; the prior datasets, a comma-separated list
--   {{delta_ppm}}               delta in parts per million (0.35 -> 350000): the top
--                               ceil(delta * N) prior frames are kept, in exact integer arithmetic
--   {{min_flow}}                small-motion filter: frames whose largest flow is under this many
--                               px are neither targets nor candidates (0 turns it off)
--   {{k}}                       neighbours per target frame (the knn strategy only)
--
-- The last statement's rows are the manifest; `flowret retrieve` checks them against
-- `schemas/manifest.md` and writes `retrievals/<run>/manifest.parquet`. An extra `n_prior`
-- column, if present, gives the summary its N (else flowret counts `prior_frames` again).
--
-- The file is composed of parts (`pipelines/parts/`), each included where it stands by
-- `{{include FILE}}` (a path beside the including file, or a built-in part of that name);
-- `flowret retrieve --print-sql` shows the whole text as run.

{{include parts/flow_frames.sql}}

{{include parts/score_nearest.sql}}

{{include parts/cut_top_delta.sql}}

{{include parts/manifest_ranked.sql}}
