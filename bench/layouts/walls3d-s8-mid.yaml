# `pipeline layout walls --dim 3 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: walls3d-s8-mid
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
    low: [-0.3876, -1.0, -1.0]
    high: [-0.2707, -0.3074, 1.0]
- box:
    low: [-0.3876, 0.2017, -1.0]
    high: [-0.2707, 1.0, 1.0]
- box:
    low: [-0.3876, -0.3074, -1.0]
    high: [-0.2707, 0.2017, 0.0506]
- box:
    low: [-0.3876, -0.3074, 0.6084]
    high: [-0.2707, 0.2017, 1.0]
- box:
    low: [0.3331, -1.0, -1.0]
    high: [0.423, 0.1925, 1.0]
- box:
    low: [0.3331, 0.6465, -1.0]
    high: [0.423, 1.0, 1.0]
- box:
    low: [0.3331, 0.1925, -1.0]
    high: [0.423, 0.6465, -0.7714]
- box:
    low: [0.3331, 0.1925, -0.1734]
    high: [0.423, 0.6465, 1.0]
