# a small maze: three staggered walls and a spur, regions at two corners
name: maze2d
dimension: 2
bounds: {low: [0.0, 0.0], high: [10.0, 10.0]}
start_region: {low: [0.2, 0.2], high: [2.0, 2.0]}
goal_region: {low: [8.0, 8.0], high: [9.8, 9.8]}
inflation: 0.15
obstacles:
  - box: {low: [0.0, 3.0], high: [7.0, 3.5]}
  - box: {low: [3.0, 6.0], high: [10.0, 6.5]}
  - box: {low: [5.0, 3.5], high: [5.5, 5.0]}
  - box: {low: [1.5, 7.5], high: [2.0, 10.0]}
