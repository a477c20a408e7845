# the start region sits inside a U whose mouth faces away from the goal
name: bugtrap2d
dimension: 2
bounds: {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-0.35, -0.35], high: [0.05, 0.35]}
goal_region: {low: [0.6, -0.9], high: [0.95, 0.9]}
inflation: 0.03
obstacles:
  - box: {low: [0.15, -0.5], high: [0.25, 0.5]}
  - box: {low: [-0.5, 0.45], high: [0.25, 0.55]}
  - box: {low: [-0.5, -0.55], high: [0.25, -0.45]}
