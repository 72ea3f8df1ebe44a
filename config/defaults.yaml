# Every setting with its default (the via-points task).  `cpi2 reproduce --task via-gains` applies
# its preset on top (policy.kappa_v 25, policy.fit_stiffness true), and so do via-points-boolean and
# coupling (see cpi2_ros/core/settings.py TASK_PRESETS and docs/science.md).  null: the value of the
# key named in the comment of settings.py (demo.duration: plant.duration; policy.dmp_*: the C-DMP's).
plant:
  mass: 1.0
  damping: 1.0
  dt: 0.002
  duration: 0.5
  x0: [0.0, 0.0]
  v0: [0.0, 0.0]
  field:
    start: [0.0, 0.0]
    end: [1.0, 1.0]
    divergence: 0.0
    width: 0.05
    push: [0.0, 0.0]
    stretch: [0.0, 0.0]
demo:
  start: [0.0, 0.0]
  goal: [1.0, 1.0]
  n_demos: 5
  jitter: [0.05, 0.02]
  seed: 0
  duration: null
policy:
  n_basis: 10
  width: 0.5
  kappa_v: 10.0
  stiffness_init: 150.0
  fit_stiffness: false
  stiffness_range: [100.0, 200.0]
  min_eigenvalue: 1.0
  max_stiffness: 5000.0
  stiffness_structure: full
  dmp_alpha_z: 25.0
  dmp_beta_z: 6.25
  dmp_nu_end: 0.01
  dmp_feedforward: false
  dmp_damping: fixed
  dmp_stiffness_init: null
  dmp_width: null
exploration:
  mu: 0.03
  stiffness: 10.0
  dmp_weights: 20.0
  dmp_gains: 10.0
  decay: 0.99
learner:
  n_rollouts: 10
  n_reuse: 5
  h_lambda: 10.0
  power_lambda: 1000000000.0
  power_decay: fractional
task:
  via_points:
  - [0.4, 0.2]
  - [0.6, 0.8]
  via_times: [0.2, 0.4]
  weight: 10000000000.0
  control_weight: 0.001
  tolerance: 0.01
  via_gains:
  - - [250.0, 20.0]
    - [20.0, 150.0]
  - - [150.0, -20.0]
    - [-20.0, 250.0]
  gain_weight: 100000.0
  gain_tolerance: 5.0
  goal_weight: 0.0
  goal_tolerance: 0.02
  corridor:
  - [0.0, 0.0]
  - [1.0, 1.0]
  corridor_weight: 10000000.0
  corridor_tolerance: 0.01
  stiffness_weight: 1.0
  boolean_levels:
  - 0.01
  - 0.02
  - 0.03
  - 0.04
  - 0.05
  - 0.06
  - 0.07
  - 0.08
  - 0.09
  - 0.1
  - 0.11
  - 0.12
  - 0.13
  - 0.14
  - 0.15
  - 0.16
  - 0.17
  - 0.18
  - 0.19
  - 0.2
  - 0.21
  - 0.22
  - 0.23
  - 0.24
  - 0.25
  - 0.26
  - 0.27
  - 0.28
  - 0.29
  - 0.3
  - 0.31
  - 0.32
  - 0.33
  - 0.34
  - 0.35
  - 0.36
  - 0.37
  - 0.38
  - 0.39
  - 0.4
  - 0.41
  - 0.42
  - 0.43
  - 0.44
  - 0.45
  - 0.46
  - 0.47
  - 0.48
  - 0.49
  - 0.5
experiment:
  seeds: 10
  seed_offset: 0
  rollouts: 2005
  algorithms: [cpi2, pi2, power]
  engine: auto
