# `pipeline layout forest --dim 3 --seed 8` with the start and goal regions moved to the middle of opposite faces: x in the first and the last fifth of the bounds, every other axis in [-0.2, 0.2]
name: forest3d-s8-mid
dimension: 3
bounds:
  low: [-1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0]
start_region:
  low: [-1.0, -0.2, -0.2]
  high: [-0.6, 0.2, 0.2]
goal_region:
  low: [0.6, -0.2, -0.2]
  high: [1.0, 0.2, 0.2]
inflation: 0.04
obstacles:
- sphere:
    center: [0.338, 0.8477, -0.4273]
    radius: 0.131
- sphere:
    center: [0.1813, 0.4099, 0.7865]
    radius: 0.1422
- sphere:
    center: [0.4087, -0.559, -0.1699]
    radius: 0.2486
- sphere:
    center: [0.5417, 0.1962, -0.3169]
    radius: 0.223
- sphere:
    center: [0.607, 0.5709, 0.0206]
    radius: 0.1808
- sphere:
    center: [-0.6885, -0.4108, 0.3109]
    radius: 0.1257
- sphere:
    center: [0.4199, -0.6839, -0.2791]
    radius: 0.1634
- sphere:
    center: [0.2809, 0.6738, 0.7243]
    radius: 0.2422
- sphere:
    center: [0.6213, 0.0898, -0.2689]
    radius: 0.1584
- sphere:
    center: [0.4018, -0.6578, -0.4007]
    radius: 0.2173
- sphere:
    center: [-0.2694, 0.2679, 0.3909]
    radius: 0.1695
- sphere:
    center: [0.0263, 0.7492, 0.3744]
    radius: 0.1969
- sphere:
    center: [-0.122, 0.7424, -0.1117]
    radius: 0.2401
- sphere:
    center: [-0.0916, -0.4792, -0.1431]
    radius: 0.1738
- sphere:
    center: [-0.7522, 0.4341, 0.7496]
    radius: 0.1918
- sphere:
    center: [0.8481, 0.1077, -0.7859]
    radius: 0.1619
