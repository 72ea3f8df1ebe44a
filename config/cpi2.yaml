# ROS 2 parameters of the cpi2_ros nodes (ros2 run ... --ros-args --params-file config/cpi2.yaml).
# The /** wildcard matches the nodes under any namespace (/worker_0/simulator, ...).
# The learning settings themselves (basis, exploration, task coordinates) live in the
# nested settings schema: point `settings_file` at a YAML like config/via_points.yaml.
/**/simulator:
  ros__parameters:
    mass: 1.0              # m [kg]
    damping: 1.0           # d [N s/m]
    dt: 0.002              # [s]; the sim-time step
    x0: [0.0, 0.0]         # start position, reset at every rollout [m]
    v0: [0.0, 0.0]         # start velocity [m/s]
    # the force field (settings plant.field; cpi2 run passes the task's): none by default
    field_start: [0.0, 0.0]    # its axis runs from here [m] ...
    field_end: [1.0, 1.0]      # ... towards here [m]
    field_divergence: 0.0      # outward force per metre off the axis [N/m]
    field_width: 0.05          # the ridge's width [m]
    field_push: [0.0, 0.0]     # constant force along and across the axis [N]
    field_stretch: [0.0, 0.0]  # along-distance from field_start where the field acts, [on, off) [m]
    max_position: 100.0    # a rollout leaving |x| <= this is ended as invalid [m]
    max_velocity: 1000.0   # [m/s]
    max_acceleration: 100000.0  # commands beyond this never reach the plant [m/s^2]
    max_steps: 1000000
    resend_s: 0.2          # a state without its command for about this long is sent again [s]
    step_reliability: best_effort  # state's QoS offer; reliable when a learner records per-step topics
/**/impedance_controller:
  ros__parameters:
    max_stiffness: 5000.0  # policies with a stiffness eigenvalue above this are refused [N/m]
    max_position: 100.0
    max_velocity: 1000.0
    max_acceleration: 100000.0
    step_reliability: best_effort  # command/stiffness/desired QoS offer; reliable to record them
/**/learner:
  ros__parameters:
    task: via-points       # via-points | via-gains | via-points-boolean | coupling
    algorithm: cpi2        # cpi2 | pi2 | power
    seed: 0
    rollouts: 60
    out_dir: cpi2_run
    settings_file: ""      # nested settings YAML ("" = the defaults of the task)
    workers: [""]          # namespaces of simulator+controller pairs; "" = root
    rollout_timeout: 10.0  # [s] of silence before a rollout is re-run
    discovery_timeout: 60.0
    done_grace: 5.0        # [s] to wait for messages trailing rollout/done
    record_bags: true
    record: [rollout]  # rollout: policy, start, rollout/done trajectory (always); add state, command, clock, stiffness, desired for per-step topics
    write_figures: true
    resume: false
    trust_peers: false     # true: record only messages published by the workers' own nodes (GID check)
