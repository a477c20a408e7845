# Preset 'paper': Yamashita & Nishida's configuration, to reproduce their result and
# compare: one RRT path per pair, pruning + shortcut + B-spline, depth 2 (N1, N2, N3).
# Apply with `pipeline preset paper`; it keeps your `env:` line.
# The active environment: change this one line to plan in another one.
env: data/envs/paper2d.yaml
seed: 7

sample:
  n_pairs: 1100        # the paper: 1,100 pairs, 1,000 for training and 100 for testing
  max_redraws: 100

plan:
  planner: RRT         # RRT (the paper's), RRTConnect or RRTstar
  restarts: 1          # the paper: one RRT path per pair
  max_checks: 20000    # deterministic per-solve budget, in motion checks
  time_limit: 10.0     # wall-clock safety net per solve, seconds
  range: 0.0           # RRT step; 0 lets OMPL choose
  goal_bias: 0.05
  chunk_size: 32       # pairs per worker process; part of the RNG derivation
  probe_pairs: 50      # stop early if none of the first N pairs solves

filter:
  max_std: 2.0         # drop paths whose length deviates by more than 2 std from the mean

smooth:
  steps: [reduce_vertices, partial_shortcut, bspline]   # pruning, shortcut, B-spline (sec. 2.1)
  keep: shortest       # per pair, the shortest smoothed restart

midpoints:
  depth: 2             # N1, N2, N3: 5-point paths
  consensus_rounds: 0  # each pair keeps its own RRT path
  alternatives: 0      # one route per pair

train:
  n_test: 100
  val_fraction: 0.1
  hidden_layers: 4     # the paper's Table 2: 4 hidden layers of 30 ReLU units
  hidden_units: 30
  batch_size: 50
  lr: 0.001
  max_epochs: 300
  patience: 0
  lr_decay: false
  experts: 1           # one hierarchy, plain regression

evaluate:
  planner: RRT
  max_checks: 20000
  time_limit: 10.0
  recall_repeats: 200
  plot_paths: 20

# How to run, not what to compute: no stage depends on these.
resources:
  n_jobs: 2
  backend: local       # local (fork server), loky, dask (set address), ray, sequential
  address: ""
