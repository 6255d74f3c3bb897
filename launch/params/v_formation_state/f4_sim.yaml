/f4/sim:
  ros__parameters:
    wait_for_start: false
    robot: f4
    initial_pose: [-1.1356, 1.1, 0.5235987755982988]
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
