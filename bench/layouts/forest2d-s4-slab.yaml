# `pipeline layout forest --dim 2 --seed 4` with the start and goal regions widened to slabs: x in the first and the last fifth of the bounds, every other axis whole
name: forest2d-s4-slab
dimension: 2
bounds:
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
start_region:
  low: [-1.0, -1.0]
  high: [-0.6, 1.0]
goal_region:
  low: [0.6, -1.0]
  high: [1.0, 1.0]
inflation: 0.04
obstacles:
- sphere:
    center: [0.3631, 0.3821]
    radius: 0.1079
- sphere:
    center: [0.0532, -0.4117]
    radius: 0.1292
- sphere:
    center: [-0.2011, -0.4662]
    radius: 0.1634
- sphere:
    center: [0.4514, -0.2077]
    radius: 0.1401
- sphere:
    center: [0.6729, 0.7527]
    radius: 0.0982
- sphere:
    center: [-0.561, 0.2267]
    radius: 0.146
- sphere:
    center: [0.3832, 0.1819]
    radius: 0.158
- sphere:
    center: [0.8191, -0.333]
    radius: 0.1616
- sphere:
    center: [0.2799, -0.6053]
    radius: 0.1232
- sphere:
    center: [0.0328, -0.7772]
    radius: 0.1067
- sphere:
    center: [-0.0942, 0.5144]
    radius: 0.1293
- sphere:
    center: [-0.0491, -0.6946]
    radius: 0.1405
- sphere:
    center: [-0.4673, 0.3241]
    radius: 0.0903
- sphere:
    center: [0.0242, -0.5107]
    radius: 0.1607
