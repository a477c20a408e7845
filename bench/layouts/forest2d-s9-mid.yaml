# `pipeline layout forest --dim 2 --seed 9` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: forest2d-s9-mid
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
- sphere:
    center: [-0.261, -0.1447]
    radius: 0.095
- sphere:
    center: [-0.4156, 0.1701]
    radius: 0.0929
- sphere:
    center: [0.6075, -0.1478]
    radius: 0.1561
- sphere:
    center: [0.6833, -0.5694]
    radius: 0.1256
- sphere:
    center: [0.8424, 0.8287]
    radius: 0.1769
- sphere:
    center: [0.2577, 0.5986]
    radius: 0.1186
- sphere:
    center: [0.5622, -0.8401]
    radius: 0.1542
- sphere:
    center: [0.4864, 0.2016]
    radius: 0.1648
- sphere:
    center: [-0.1352, 0.7296]
    radius: 0.1676
- sphere:
    center: [-0.3077, 0.0344]
    radius: 0.0827
- sphere:
    center: [-0.5765, 0.1312]
    radius: 0.1164
- sphere:
    center: [-0.5388, 0.7293]
    radius: 0.1252
- sphere:
    center: [-0.138, 0.4659]
    radius: 0.0945
