# The pipeline, in DVC's own schema: `pipeline run all` and `dvc repro` both run it.
# ${...} is interpolated from params.yaml, so the env dependency follows `env:`.
# Each stage lists exactly the code it runs: its module in stages/ and the project files that
# module imports (`python -m pipeline.codedeps` prints them; tests/test_codedeps.py checks).
# Wall-clock figures (reports/*_timing.json) are written beside the outputs but are no output
# or dependency of any stage: a rerun with identical results leaves dvc.lock unchanged.
stages:
  sample:
    desc: "Draw start/goal pairs from the two regions"
    cmd: python -m stages.sample
    deps:
      - ${env}
      - pipeline/artifacts.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/geometry.py
      - pipeline/inputs.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/sampling.py
      - pipeline/seeds.py
      - pipeline/stage_main.py
      - stages/__init__.py
      - stages/sample.py
    params:
      - seed
      - sample
    outs:
      - data/endpoints.parquet
  plan:
    desc: "OMPL RRT for every pair, K restarts, in parallel worker processes"
    cmd: python -m stages.plan
    deps:
      - ${env}
      - data/endpoints.parquet
      - pipeline/artifacts.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/fastpath.py
      - pipeline/feasibility.py
      - pipeline/fingerprint.py
      - pipeline/geometry.py
      - pipeline/hashing.py
      - pipeline/inputs.py
      - pipeline/kernel_cache.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/planning.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/reuse.py
      - pipeline/seeds.py
      - pipeline/stage_main.py
      - pipeline/worker.py
      - pipeline/worker_preload.py
      - stages/__init__.py
      - stages/plan.py
    params:
      - seed
      - plan
    outs:
      - data/paths_raw.parquet
  filter:
    desc: "Drop unsolved paths and length outliers"
    cmd: python -m stages.filter
    deps:
      - ${env}
      - data/paths_raw.parquet
      - pipeline/artifacts.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/geometry.py
      - pipeline/inputs.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/stage_main.py
      - stages/__init__.py
      - stages/filter.py
    params:
      - filter
    outs:
      - data/paths_filtered.parquet
      - reports/filter.json      # cached: DVC keeps no run-cache for a stage with an uncached out
  smooth:
    desc: "PathSimplifier steps, then the shortest restart per pair"
    cmd: python -m stages.smooth
    deps:
      - ${env}
      - data/paths_filtered.parquet
      - pipeline/artifacts.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/fastpath.py
      - pipeline/geometry.py
      - pipeline/inputs.py
      - pipeline/kernel_cache.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/planning.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/reuse.py
      - pipeline/seeds.py
      - pipeline/smoothing.py
      - pipeline/stage_main.py
      - pipeline/worker.py
      - pipeline/worker_preload.py
      - stages/__init__.py
      - stages/smooth.py
    params:
      - seed
      - plan
      - smooth
    outs:
      - data/paths_smooth.parquet
      - data/smooth_restarts.parquet
  midpoints:
    desc: "Hierarchical arc-length midpoints: one training table per network"
    cmd: python -m stages.midpoints
    deps:
      - ${env}
      - data/paths_smooth.parquet
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/fastpath.py
      - pipeline/geometry.py
      - pipeline/inputs.py
      - pipeline/kernel_cache.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/routes.py
      - pipeline/seeds.py
      - pipeline/stage_main.py
      - stages/__init__.py
      - stages/midpoints.py
    params:
      - midpoints
    outs:
      - data/midpoints.parquet
  train:
    desc: "One MLP per node of the midpoint hierarchy, trained together as one batched model"
    cmd: python -m stages.train
    deps:
      - ${env}
      - data/midpoints.parquet
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/fastpath.py
      - pipeline/geometry.py
      - pipeline/hashing.py
      - pipeline/inputs.py
      - pipeline/kernel_cache.py
      - pipeline/modelcard.py
      - pipeline/nets.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/plots.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/recall.py
      - pipeline/reuse.py
      - pipeline/routes.py
      - pipeline/seeds.py
      - pipeline/stage_main.py
      - pipeline/training.py
      - stages/__init__.py
      - stages/train.py
    params:
      - seed
      - train
    outs:
      - models/lmln
  evaluate:
    desc: "Recall the test pairs, check them exactly, repair, compare with RRT; plots and MCAP"
    cmd: python -m stages.evaluate
    deps:
      - ${env}
      - data/midpoints.parquet
      - models/lmln
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/evaluation.py
      - pipeline/fastpath.py
      - pipeline/geometry.py
      - pipeline/inputs.py
      - pipeline/kernel_cache.py
      - pipeline/mcap_export.py
      - pipeline/modelcard.py
      - pipeline/nets.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/planning.py
      - pipeline/plots.py
      - pipeline/procs.py
      - pipeline/progress.py
      - pipeline/recall.py
      - pipeline/repair.py
      - pipeline/routes.py
      - pipeline/sampling.py
      - pipeline/seeds.py
      - pipeline/smoothing.py
      - pipeline/stage_main.py
      - pipeline/training.py
      - pipeline/worker.py
      - pipeline/worker_preload.py
      - stages/__init__.py
      - stages/evaluate.py
    params:
      - seed
      - smooth
      - evaluate
    outs:
      - reports/evaluate.parquet
      - reports/evaluate.mcap
    metrics:
      - metrics/evaluate.json:
          cache: false
    plots:
      - plots
