# no obstacles at all: the straight chord is every answer (depth 1)
name: empty2d
dimension: 2
bounds: {low: [0.0, 0.0], high: [1.0, 1.0]}
start_region: {low: [0.0, 0.0], high: [0.2, 0.2]}
goal_region: {low: [0.8, 0.8], high: [1.0, 1.0]}
inflation: 0.02
obstacles: []
