# an L-shaped duct: the goal is round a corner of a 3D corridor
name: corridor3d
dimension: 3
bounds: {low: [0.0, 0.0, 0.0], high: [3.0, 3.0, 1.0]}
start_region: {low: [0.1, 0.1, 0.1], high: [0.9, 0.9, 0.9]}
goal_region: {low: [2.1, 2.1, 0.1], high: [2.9, 2.9, 0.9]}
inflation: 0.04
obstacles:
  - box: {low: [1.0, 0.0, 0.0], high: [3.0, 2.0, 1.0]}
  - box: {low: [0.4, 1.2, 0.0], high: [0.6, 1.6, 0.5]}
