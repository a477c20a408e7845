# start and goal anywhere in the square, one box in the middle: every side of it is a route
name: onebox2d-anywhere
dimension: 2
bounds: {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, -1.0], high: [1.0, 1.0]}
goal_region: {low: [-1.0, -1.0], high: [1.0, 1.0]}
inflation: 0.05
obstacles:
  - box: {low: [-0.3, -0.3], high: [0.3, 0.3]}
