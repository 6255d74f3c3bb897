/f1/sim:
  ros__parameters:
    wait_for_start: false
    robot: f1
    initial_pose: [2.5666, -1.7, 1.5707963267948966]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 1.5
    w_max: 3.0
    disturbance: paper
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 2
    cmd_timeout: 0.35
