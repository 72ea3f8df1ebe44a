# Settings for `cpi2 reproduce/run --config config/via_points.yaml` (and the learner's
# settings_file parameter).  Give only the keys you change; the full schema with its
# defaults is in config/defaults.yaml.  These are the paper's via-points.
task:
  via_points: [[0.4, 0.2], [0.6, 0.8]]
  via_times: [0.2, 0.4]
