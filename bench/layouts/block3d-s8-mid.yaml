# `pipeline layout block --dim 3 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: block3d-s8-mid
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
    low: [-0.265, -0.265, -0.265]
    high: [0.265, 0.265, 0.265]
- box:
    low: [-0.8045, -0.0874, -0.0874]
    high: [-0.6297, 0.0874, 0.0874]
- box:
    low: [0.6338, -0.0628, -0.0628]
    high: [0.7594, 0.0628, 0.0628]
- box:
    low: [-0.0746, -0.7631, -0.0746]
    high: [0.0746, -0.6139, 0.0746]
- box:
    low: [-0.0672, 0.6151, -0.0672]
    high: [0.0672, 0.7495, 0.0672]
- box:
    low: [-0.0777, -0.0777, -0.8084]
    high: [0.0777, 0.0777, -0.653]
- box:
    low: [-0.0952, -0.0952, 0.5897]
    high: [0.0952, 0.0952, 0.7802]
