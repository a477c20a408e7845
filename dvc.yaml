# The pipeline, in DVC's own schema: `pipeline run all` and `dvc repro` both run it.
# ${...} is interpolated from params.yaml, so the env dependency follows `env:`.
# Each stage lists the code it runs (its module and the library modules it imports).
stages:
  sample:
    desc: "Draw start/goal pairs from the two regions"
    cmd: python -m stages.sample
    deps:
      - ${env}
      - stages/sample.py
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/feasibility.py
      - pipeline/geometry.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/progress.py
      - pipeline/stage_main.py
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
      - stages/plan.py
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/feasibility.py
      - pipeline/geometry.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/planning.py
      - pipeline/progress.py
      - pipeline/stage_main.py
      - pipeline/worker.py
    params:
      - seed
      - plan
    outs:
      - data/paths_raw.parquet
      - reports/plan_timing.json:
          cache: false
  filter:
    desc: "Drop unsolved paths and length outliers"
    cmd: python -m stages.filter
    deps:
      - ${env}
      - data/paths_raw.parquet
      - stages/filter.py
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/feasibility.py
      - pipeline/geometry.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/progress.py
      - pipeline/stage_main.py
    params:
      - filter
    outs:
      - data/paths_filtered.parquet
      - reports/filter.json:
          cache: false
  smooth:
    desc: "PathSimplifier steps, then the shortest restart per pair"
    cmd: python -m stages.smooth
    deps:
      - ${env}
      - data/paths_filtered.parquet
      - stages/smooth.py
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/feasibility.py
      - pipeline/geometry.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/planning.py
      - pipeline/progress.py
      - pipeline/stage_main.py
      - pipeline/worker.py
    params:
      - seed
      - plan
      - smooth
    outs:
      - data/paths_smooth.parquet
  midpoints:
    desc: "Hierarchical arc-length midpoints: one training table per network"
    cmd: python -m stages.midpoints
    deps:
      - ${env}
      - data/paths_smooth.parquet
      - stages/midpoints.py
      - pipeline/artifacts.py
      - pipeline/dataset.py
      - pipeline/env.py
      - pipeline/errors.py
      - pipeline/feasibility.py
      - pipeline/geometry.py
      - pipeline/parallel.py
      - pipeline/params.py
      - pipeline/paths.py
      - pipeline/progress.py
      - pipeline/stage_main.py
    params:
      - midpoints
    outs:
      - data/midpoints.parquet
