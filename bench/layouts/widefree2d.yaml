# start anywhere in the left third, goal anywhere in the right third, scattered clutter
name: widefree2d
dimension: 2
bounds: {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, -1.0], high: [-0.5, 1.0]}
goal_region: {low: [0.5, -1.0], high: [1.0, 1.0]}
inflation: 0.03
obstacles:
  - sphere: {center: [0.0, 0.0], radius: 0.25}
  - box: {low: [-0.3, 0.45], high: [0.1, 0.65]}
  - box: {low: [0.05, -0.7], high: [0.35, -0.4]}
  - sphere: {center: [-0.25, -0.55], radius: 0.12}
  - sphere: {center: [0.3, 0.35], radius: 0.1}
