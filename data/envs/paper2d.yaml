# The paper's 2D problem (Yamashita & Nishida, sec. 4.1): C = [-1,1]^2,
# starts from the top-left corner region, goals from the bottom-right one.
# The paper's Fig. 4 is not in its text, so the obstacles are ours: a central
# block joined to a wall from the left edge, a wall hanging from the top, and
# a disc beside the block. Every path must pass through the gap between the
# top wall and the block, then bend down around the disc.
name: paper2d
dimension: 2
bounds:       {low: [-1.0, -1.0], high: [1.0, 1.0]}
start_region: {low: [-1.0, 0.5],  high: [-0.5, 1.0]}
goal_region:  {low: [0.5, -1.0],  high: [1.0, -0.5]}
inflation: 0.1
obstacles:
  - box:    {low: [-0.6, -0.6], high: [0.2, 0.2]}     # central block
  - box:    {low: [-1.0, -0.35], high: [-0.55, -0.25]} # wall from the left edge to the block
  - box:    {low: [-0.05, 0.55], high: [0.15, 1.0]}   # wall hanging from the top edge
  - sphere: {center: [0.33, -0.3], radius: 0.12}      # disc right of the block
