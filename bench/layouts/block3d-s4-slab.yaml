# `pipeline layout block --dim 3 --seed 4` with the start and goal regions widened to slabs: x in the first and the last fifth of the bounds, every other axis whole
name: block3d-s4-slab
dimension: 3
bounds:
  low: [-1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0]
start_region:
  low: [-1.0, -1.0, -1.0]
  high: [-0.6, 1.0, 1.0]
goal_region:
  low: [0.6, -1.0, -1.0]
  high: [1.0, 1.0, 1.0]
inflation: 0.05
obstacles:
- box:
    low: [-0.2893, -0.2893, -0.2893]
    high: [0.2893, 0.2893, 0.2893]
- box:
    low: [-0.7886, -0.0893, -0.0893]
    high: [-0.61, 0.0893, 0.0893]
- box:
    low: [0.6335, -0.0815, -0.0815]
    high: [0.7965, 0.0815, 0.0815]
- box:
    low: [-0.078, -0.7569, -0.078]
    high: [0.078, -0.6009, 0.078]
- box:
    low: [-0.0962, 0.5611, -0.0962]
    high: [0.0962, 0.7534, 0.0962]
- box:
    low: [-0.0705, -0.0705, -0.7286]
    high: [0.0705, 0.0705, -0.5877]
- box:
    low: [-0.0826, -0.0826, 0.6507]
    high: [0.0826, 0.0826, 0.8159]
