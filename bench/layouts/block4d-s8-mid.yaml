# `pipeline layout block --dim 4 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: block4d-s8-mid
dimension: 4
bounds:
  low: [-1.0, -1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0, 1.0]
start_region:
  low: [-1.0, -0.2, -0.2, -0.2]
  high: [-0.6, 0.2, 0.2, 0.2]
goal_region:
  low: [0.6, -0.2, -0.2, -0.2]
  high: [1.0, 0.2, 0.2, 0.2]
inflation: 0.05
obstacles:
- box:
    low: [-0.2958, -0.2958, -0.2958, -0.2958]
    high: [0.2958, 0.2958, 0.2958, 0.2958]
- box:
    low: [-0.7701, -0.0836, -0.0836, -0.0836]
    high: [-0.6028, 0.0836, 0.0836, 0.0836]
- box:
    low: [0.5586, -0.0955, -0.0955, -0.0955]
    high: [0.7496, 0.0955, 0.0955, 0.0955]
- box:
    low: [-0.0773, -0.7676, -0.0773, -0.0773]
    high: [0.0773, -0.613, 0.0773, 0.0773]
- box:
    low: [-0.0824, 0.623, -0.0824, -0.0824]
    high: [0.0824, 0.7878, 0.0824, 0.0824]
- box:
    low: [-0.0855, -0.0855, -0.7845, -0.0855]
    high: [0.0855, 0.0855, -0.6134, 0.0855]
- box:
    low: [-0.0862, -0.0862, 0.5764, -0.0862]
    high: [0.0862, 0.0862, 0.7488, 0.0862]
- box:
    low: [-0.09, -0.09, -0.09, -0.8199]
    high: [0.09, 0.09, 0.09, -0.6398]
- box:
    low: [-0.06, -0.06, -0.06, 0.5974]
    high: [0.06, 0.06, 0.06, 0.7175]
