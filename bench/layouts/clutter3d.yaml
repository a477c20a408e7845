# boxes and balls mixed, start and goal on opposite faces
name: clutter3d
dimension: 3
bounds: {low: [0.0, 0.0, 0.0], high: [4.0, 4.0, 2.0]}
start_region: {low: [0.0, 0.0, 0.0], high: [0.6, 4.0, 2.0]}
goal_region: {low: [3.4, 0.0, 0.0], high: [4.0, 4.0, 2.0]}
inflation: 0.05
obstacles:
  - box: {low: [1.2, 0.5, 0.0], high: [1.6, 2.0, 1.4]}
  - box: {low: [1.3, 2.6, 0.6], high: [1.7, 3.8, 2.0]}
  - sphere: {center: [2.3, 1.5, 1.0], radius: 0.45}
  - sphere: {center: [2.6, 3.0, 0.6], radius: 0.4}
  - box: {low: [2.8, 0.2, 0.8], high: [3.1, 1.0, 2.0]}
  - sphere: {center: [1.0, 3.2, 1.2], radius: 0.3}
