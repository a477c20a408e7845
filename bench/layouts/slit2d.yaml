# two rooms joined by one narrow slit off the diagonal
name: slit2d
dimension: 2
bounds: {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, -1.0], high: [-0.4, 1.0]}
goal_region: {low: [0.4, -1.0], high: [1.0, 1.0]}
inflation: 0.02
obstacles:
  - box: {low: [-0.05, -1.0], high: [0.05, 0.55]}
  - box: {low: [-0.05, 0.67], high: [0.05, 1.0]}
