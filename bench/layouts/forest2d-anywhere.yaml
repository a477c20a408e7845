# `pipeline layout forest --dim 2 --seed 7` with start and goal anywhere in the bounds
name: forest2d-anywhere
dimension: 2
bounds:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
start_region:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
goal_region:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
inflation: 0.04
obstacles:
- sphere:
    center: [0.3305, 0.4873]
    radius: 0.113
- sphere:
    center: [0.5341, 0.4653]
    radius: 0.1492
- sphere:
    center: [0.7316, -0.16]
    radius: 0.1651
- sphere:
    center: [0.2033, -0.0834]
    radius: 0.1509
- sphere:
    center: [-0.7241, 0.2952]
    radius: 0.1675
- sphere:
    center: [-0.365, -0.5467]
    radius: 0.0841
- sphere:
    center: [0.1282, 0.3456]
    radius: 0.1044
- sphere:
    center: [-0.753, -0.8386]
    radius: 0.1297
- sphere:
    center: [-0.5761, -0.2388]
    radius: 0.1716
- sphere:
    center: [0.6434, -0.0758]
    radius: 0.1019
- sphere:
    center: [-0.335, 0.4281]
    radius: 0.1393
- sphere:
    center: [-0.4735, 0.846]
    radius: 0.0864
- sphere:
    center: [-0.07, -0.1485]
    radius: 0.1273
- sphere:
    center: [0.8146, 0.2309]
    radius: 0.168
- sphere:
    center: [-0.1902, -0.5507]
    radius: 0.1062
