# `pipeline layout pillars --dim 2 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: pillars2d-s8-mid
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
inflation: 0.04
obstacles:
- box:
    low: [-0.703, -0.6837]
    high: [-0.5112, -0.4918]
- box:
    low: [-0.6962, -0.1625]
    high: [-0.4082, 0.1254]
- box:
    low: [-0.6639, 0.5436]
    high: [-0.4762, 0.7314]
- box:
    low: [-0.084, -0.6477]
    high: [0.1037, -0.4601]
- box:
    low: [-0.0748, -0.0771]
    high: [0.1391, 0.1368]
- box:
    low: [-0.1342, 0.4049]
    high: [0.1392, 0.6782]
- box:
    low: [0.5006, -0.7621]
    high: [0.7221, -0.5406]
- box:
    low: [0.5105, -0.0897]
    high: [0.6923, 0.0921]
- box:
    low: [0.4468, 0.5201]
    high: [0.6563, 0.7297]
