/f2/sim:
  ros__parameters:
    wait_for_start: false
    robot: f2
    initial_pose: [1.5, 3.0, 0.0]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 0.0
    w_max: 0.0
    disturbance: paper
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 3
    cmd_timeout: 0.35
