# The active environment: change this one line to plan in another one.
env: data/envs/paper2d.yaml
seed: 7

sample:
  n_pairs: 1100        # the paper: 1,100 pairs, 1,000 for training and 100 for testing
  max_redraws: 100

plan:
  planner: RRT         # RRT (the paper's), RRTConnect or RRTstar
  restarts: 8          # solves per pair; smooth keeps the shortest (FINDINGS.md)
  max_checks: 20000    # deterministic per-solve budget, in motion checks
  time_limit: 10.0     # wall-clock safety net per solve, seconds
  range: 0.0           # RRT step; 0 lets OMPL choose
  goal_bias: 0.05
  chunk_size: 32       # pairs per worker process; part of the RNG derivation
  probe_pairs: 50      # stop early if none of the first N pairs solves
  reuse: none          # valid: after an obstacle edit keep the solves that stay clear, replan the rest
  reuse_gain: 0.01     # ... and replan pairs that space freed by the edit could shorten by > 1%

filter:
  max_std: 2.0         # drop paths whose length deviates by more than 2 std from the mean

smooth:
  steps: [reduce_vertices, partial_shortcut, simplify_max]
  keep: shortest       # per pair, the shortest smoothed restart

midpoints:
  depth: auto          # the smallest depth whose points keep the paths clear (the paper: 2)
  max_depth: 6         # auto chooses at most this (2^6 - 1 = 63 networks)
  oracle_target: 0.995 # share of the dataset's paths that must stay clear at that depth
  clearance: 0.5       # ... by half the inflation, so that a near miss of the network still clears
  consensus_rounds: 10 # neighbouring pairs share routes: one route per region of endpoints
  neighbours: 12
  alternatives: 15     # other valid routes kept per pair (neighbours' and typical routes moved onto it)
  alternative_ratio: 1.3  # ... at most 1.3 x the pair's own length; the experts learn one each
  route_clusters: 16   # ... typical routes taken from 16 clusters of the dataset's routes

train:
  n_test: 100
  val_fraction: 0.1
  hidden_layers: 4     # the paper's Table 2: 4 hidden layers of 30 ReLU units
  hidden_units: 30
  batch_size: 50
  lr: 0.006            # with 150 epochs as good as 0.002 with 300 (bench/suite.py), in half the time
  max_epochs: 150
  patience: 0
  lr_decay: true       # cosine decay to max_epochs
  experts: 8           # K hierarchies, each on its own one of every pair's valid routes; recall tries them
  expert_levels: 2     # ... each with its own top 2 levels (where routes part); deeper ones shared
  fit_target: 0.99     # recall must answer this share of the training pairs with a clear path;
  fit_rounds: 2        # ... if not, up to 2 more schedules from the weights reached, then more pairs (run.max_pairs), then wider networks
  reuse: none          # warm: start from the previous model (and gate) when it has the same shape
  warm_epochs: 30      # ... and train this many epochs (a fifth of max_epochs), the rate decaying from warm_lr
  warm_patience: 10    # ... or stop sooner, after this many epochs without validation gain
  warm_lr: 0.002       # ... a third of lr: on an added disc (10,000 pairs) better than 0.001 and 0.006

evaluate:
  planner: RRT
  max_checks: 20000
  time_limit: 10.0
  recall_repeats: 200
  plot_paths: 20
  extra_queries: 0     # fresh query pairs beside the test pairs (bench/suite.py uses 400)

# What `pipeline run all` does beyond the stale stages; no stage depends on these.
run:
  max_pairs: 4400      # where the networks still underfit (train.fit_target), double sample.n_pairs up to this and run again
  max_hidden_units: 60 # ... and where they still do at max_pairs, double train.hidden_units up to this and train again

# How to run, not what to compute: no stage depends on these.
resources:
  n_jobs: 2
  backend: local       # local (fork server), loky, dask (set address), ray, sequential
  address: ""
