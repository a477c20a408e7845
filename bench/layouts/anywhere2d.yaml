# the paper2d obstacles, start and goal anywhere in the bounds
name: anywhere2d
dimension: 2
bounds:       {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, -1.0], high: [1.0, 1.0]}
goal_region:  {low: [-1.0, -1.0], high: [1.0, 1.0]}
inflation: 0.1
obstacles:
  - box:    {low: [-0.6, -0.6], high: [0.2, 0.2]}
  - box:    {low: [-1.0, -0.35], high: [-0.55, -0.25]}
  - box:    {low: [-0.05, 0.55], high: [0.15, 1.0]}
  - sphere: {center: [0.33, -0.3], radius: 0.12}
