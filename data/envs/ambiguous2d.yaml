# A harder 2D layout: the paper's regions, with a block straddling the diagonal
# so a path may pass it on either side. One RRT path per pair picks a side at
# random, and regression averages the two sides into the block (FINDINGS.md);
# this environment shows what the default preset's consistent paths buy.
name: ambiguous2d
dimension: 2
bounds:       {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, 0.5],  high: [-0.5, 1.0]}
goal_region:  {low: [0.5, -1.0],  high: [1.0, -0.5]}
inflation: 0.1
obstacles:
  - box: {low: [-0.3, -0.3], high: [0.3, 0.3]}     # central block on the diagonal
  - box: {low: [-0.75, 0.1], high: [-0.55, 0.35]}  # left of the block
  - box: {low: [0.55, -0.35], high: [0.75, -0.1]}  # right of the block
  - box: {low: [-0.1, 0.55], high: [0.1, 0.8]}     # above the block
  - box: {low: [-0.1, -0.8], high: [0.1, -0.55]}   # below the block
