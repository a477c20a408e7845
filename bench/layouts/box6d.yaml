# six dimensions, one box between opposite corners: 2 x 6 faces to pass by
name: box6d
dimension: 6
bounds: {low: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}
start_region: {low: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], high: [0.2, 0.2, 0.2, 0.2, 0.2, 0.2]}
goal_region: {low: [0.8, 0.8, 0.8, 0.8, 0.8, 0.8], high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}
inflation: 0.02
obstacles:
  - box: {low: [0.35, 0.35, 0.35, 0.35, 0.35, 0.35], high: [0.65, 0.65, 0.65, 0.65, 0.65, 0.65]}
