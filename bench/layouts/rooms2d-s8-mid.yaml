# `pipeline layout rooms --dim 2 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: rooms2d-s8-mid
dimension: 2
bounds:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
start_region:
  low: [-1.0, -0.2]
  high: [-0.6, 0.2]
goal_region:
  low: [0.6, -0.2]
  high: [1.0, 0.2]
inflation: 0.05
obstacles:
- box:
    low: [-0.3766, -1.0]
    high: [-0.2582, 0.6308]
- box:
    low: [0.2501, -0.5768]
    high: [0.3821, 1.0]
