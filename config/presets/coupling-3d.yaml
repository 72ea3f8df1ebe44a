# The coupling task in three dimensions (D = 3), for `cpi2 reproduce --task coupling --config ...`:
# a straight corridor from the origin to the goal (1.0, 0.6, 0.8) m, aligned with no coordinate
# axis and as long as the planar one (sqrt 2 m), so the task preset's stretch [1.2, 3.0) m puts
# the push on its last 0.21 m and on the goal.  The push across is a 3-vector perpendicular to
# the corridor, 4 N as in the plane: [along, across_x, across_y, across_z].  The stiffness that
# holds it cheaply is stiff across (a plane of two directions) and soft along, which no diagonal
# K can be (docs/dimensions.md).
demo:
  start: [0.0, 0.0, 0.0]
  goal: [1.0, 0.6, 0.8]
  jitter: [0.05, 0.02, 0.03]
plant:
  x0: [0.0, 0.0, 0.0]
  v0: [0.0, 0.0, 0.0]
  field:
    start: [0.0, 0.0, 0.0]
    end: [1.0, 0.6, 0.8]
    push: [0.0, 0.0, 3.2, -2.4]
task:
  corridor: [[0.0, 0.0, 0.0], [1.0, 0.6, 0.8]]
