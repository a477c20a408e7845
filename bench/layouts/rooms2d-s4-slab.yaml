# `pipeline layout rooms --dim 2 --seed 4` with the start and goal regions widened to slabs: x in the first and the last fifth of the bounds, every other axis whole
name: rooms2d-s4-slab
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
    low: [-0.3592, -1.0]
    high: [-0.2366, 0.5103]
- box:
    low: [0.219, -0.6242]
    high: [0.337, 1.0]
