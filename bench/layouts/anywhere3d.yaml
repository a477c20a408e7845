# the paper3d obstacles, start and goal anywhere in the bounds
name: anywhere3d
dimension: 3
bounds:       {low: [0.0, 0.0, 0.0],   high: [20.0, 20.0, 20.0]}
start_region: {low: [0.0, 0.0, 0.0],   high: [20.0, 20.0, 20.0]}
goal_region:  {low: [0.0, 0.0, 0.0],   high: [20.0, 20.0, 20.0]}
inflation: 1.0
obstacles:
  - box:    {low: [9.0, 0.0, 0.0],   high: [11.0, 20.0, 2.0]}
  - box:    {low: [9.0, 0.0, 9.0],   high: [11.0, 20.0, 20.0]}
  - box:    {low: [9.0, 0.0, 2.0],   high: [11.0, 11.0, 9.0]}
  - box:    {low: [9.0, 18.0, 2.0],  high: [11.0, 20.0, 9.0]}
  - sphere: {center: [4.0, 8.0, 8.0], radius: 2.5}
