# The via-points task in one dimension (D = 1): the paper's x-coordinates, 0.4 m at 0.2 s and
# 0.6 m at 0.4 s, on the way from 0 to 1 m.  D is the length of demo.start; every other setting of
# D numbers must match it (docs/dimensions.md).  `cpi2 reproduce --config config/presets/via-points-1d.yaml`
demo:
  start: [0.0]
  goal: [1.0]
  jitter: [0.05]
plant:
  x0: [0.0]
  v0: [0.0]
task:
  via_points: [[0.4], [0.6]]
