"""Where every artefact lives, relative to the project root (one place, no strings elsewhere).

The ``*_TIMING`` reports hold wall-clock figures: no stage declares or reads them as a
dependency or an output, so they never decide what is stale."""

ENDPOINTS = "data/endpoints.parquet"
PATHS_RAW = "data/paths_raw.parquet"
PATHS_FILTERED = "data/paths_filtered.parquet"
PATHS_SMOOTH = "data/paths_smooth.parquet"
SMOOTH_RESTARTS = "data/smooth_restarts.parquet"  # every restart smoothed: what plan.reuse reuses
MIDPOINTS = "data/midpoints.parquet"
PLAN_TIMING = "reports/plan_timing.json"
FILTER_REPORT = "reports/filter.json"
MODEL_DIR = "models/lmln"
MODEL_WEIGHTS = "models/lmln/weights.safetensors"
MODEL_CARD = "models/lmln/card.json"
TRAIN_TIMING = "reports/train_timing.json"
LEARNING_CURVES = "models/lmln/learning_curves.parquet"
EVAL_METRICS = "metrics/evaluate.json"
EVAL_TIMING = "reports/evaluate_timing.json"
EVAL_TABLE = "reports/evaluate.parquet"
EVAL_MCAP = "reports/evaluate.mcap"
PLOTS = "plots"
