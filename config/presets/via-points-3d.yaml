# The via-points task in three dimensions (D = 3): from the origin to (1, 1, 1) m through
# (0.4, 0.2, 0.5) m at 0.2 s and (0.6, 0.8, 0.7) m at 0.4 s (the paper's points in x and y, and a
# third coordinate).  Each K_j is a 3 x 3 SPS matrix with 6 free entries.  D is the length of
# demo.start; every other setting of D numbers must match it (docs/dimensions.md).
# `cpi2 reproduce --config config/presets/via-points-3d.yaml`
demo:
  start: [0.0, 0.0, 0.0]
  goal: [1.0, 1.0, 1.0]
  jitter: [0.05, 0.02, 0.03]
plant:
  x0: [0.0, 0.0, 0.0]
  v0: [0.0, 0.0, 0.0]
task:
  via_points: [[0.4, 0.2, 0.5], [0.6, 0.8, 0.7]]
