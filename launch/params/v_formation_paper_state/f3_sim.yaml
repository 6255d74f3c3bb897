/f3/sim:
  ros__parameters:
    wait_for_start: false
    robot: f3
    initial_pose: [-0.5331, -2.5026, 0.7853981633974483]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 0.0
    w_max: 0.0
    disturbance: paper
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 4
    cmd_timeout: 0.35
