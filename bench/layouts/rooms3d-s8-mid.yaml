# `pipeline layout rooms --dim 3 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: rooms3d-s8-mid
dimension: 3
bounds:
  low: [-1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0]
start_region:
  low: [-1.0, -0.2, -0.2]
  high: [-0.6, 0.2, 0.2]
goal_region:
  low: [0.6, -0.2, -0.2]
  high: [1.0, 0.2, 0.2]
inflation: 0.05
obstacles:
- box:
    low: [-0.5645, -1.0, -1.0]
    high: [-0.4604, 0.5983, 1.0]
- box:
    low: [-0.0396, -0.5984, -1.0]
    high: [0.0688, 1.0, 1.0]
- box:
    low: [0.4065, -1.0, -1.0]
    high: [0.5397, 0.5852, 1.0]
