# The paper's 3D problem (sec. 4.2): C = [0,20]^3, starts in [0,5]x[15,20]^2,
# goals in [15,20]x[0,5]^2. Obstacles are ours (Fig. 9 is not in the text):
# a wall across x = 9..11 built from four boxes around an off-centre window
# (y 11..18, z 2..9), so every path must bend down to the window and then on
# to the goal, and a ball off the direct routes that a badly recalled path hits.
name: paper3d
dimension: 3
bounds:       {low: [0.0, 0.0, 0.0],   high: [20.0, 20.0, 20.0]}
start_region: {low: [0.0, 15.0, 15.0], high: [5.0, 20.0, 20.0]}
goal_region:  {low: [15.0, 0.0, 0.0],  high: [20.0, 5.0, 5.0]}
inflation: 1.0
obstacles:
  - box:    {low: [9.0, 0.0, 0.0],   high: [11.0, 20.0, 2.0]}   # wall below the window
  - box:    {low: [9.0, 0.0, 9.0],   high: [11.0, 20.0, 20.0]}  # wall above the window
  - box:    {low: [9.0, 0.0, 2.0],   high: [11.0, 11.0, 9.0]}   # wall left of the window
  - box:    {low: [9.0, 18.0, 2.0],  high: [11.0, 20.0, 9.0]}   # wall right of the window
  - sphere: {center: [4.0, 8.0, 8.0], radius: 2.5}              # ball off the routes
