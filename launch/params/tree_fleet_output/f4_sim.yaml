/f4/sim:
  ros__parameters:
    wait_for_start: false
    robot: f4
    initial_pose: [0.0275591132430682, -2.746486891325193, 1.6107399109926497]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 1.5
    w_max: 3.0
    disturbance: paper
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 5
    cmd_timeout: 0.35
