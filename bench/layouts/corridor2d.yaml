# a 20:1 corridor with three obstacles to weave round: bounds far from square
name: corridor2d
dimension: 2
bounds: {low: [0.0, 0.0], high: [20.0, 1.0]}
start_region: {low: [0.0, 0.0], high: [2.0, 1.0]}
goal_region: {low: [18.0, 0.0], high: [20.0, 1.0]}
inflation: 0.05
obstacles:
  - box: {low: [5.0, 0.0], high: [6.0, 0.6]}
  - box: {low: [10.0, 0.4], high: [11.0, 1.0]}
  - sphere: {center: [15.0, 0.5], radius: 0.25}
