# `pipeline layout walls --dim 2 --seed 4` with the start and goal regions widened to slabs: x in the first and the last fifth of the bounds, every other axis whole
name: walls2d-s4-slab
dimension: 2
bounds:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
start_region:
  low: [-1.0, -1.0]
  high: [-0.6, 1.0]
goal_region:
  low: [0.6, -1.0]
  high: [1.0, 1.0]
inflation: 0.05
obstacles:
- box:
    low: [-0.4192, -1.0]
    high: [-0.3556, 0.0807]
- box:
    low: [-0.4192, 0.5601]
    high: [-0.3556, 1.0]
- box:
    low: [0.3271, -1.0]
    high: [0.4189, -0.9491]
- box:
    low: [0.3271, -0.494]
    high: [0.4189, 1.0]
