/robot/sim:
  ros__parameters:
    wait_for_start: false
    robot: robot
    initial_pose: [2.0, 1.0, 1.0]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 0.0
    w_max: 0.0
    disturbance: none
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 1
    cmd_timeout: 0.35
