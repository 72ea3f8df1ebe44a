# The paper's via-points with a terminal cost on the goal: phi = w_g ||g - x_T||^2 at the last
# step (eq. 4 of the paper allows it; its via-points cost has none).  See docs/science.md.
task:
  goal_weight: 1.0e+8
