# `pipeline layout block --dim 2 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: block2d-s8-mid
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
    low: [-0.2854, -0.2854]
    high: [0.2854, 0.2854]
- box:
    low: [-0.7346, -0.0691]
    high: [-0.5963, 0.0691]
- box:
    low: [0.5692, -0.0872]
    high: [0.7437, 0.0872]
- box:
    low: [-0.0858, -0.7432]
    high: [0.0858, -0.5716]
- box:
    low: [-0.0685, 0.6221]
    high: [0.0685, 0.7592]
