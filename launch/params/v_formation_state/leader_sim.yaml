/leader/sim:
  ros__parameters:
    wait_for_start: false
    robot: leader
    initial_pose: [0.3, 0.5, 1.7453292519943295]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 1.5
    w_max: 3.0
    disturbance: none
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 1
    cmd_timeout: 0.35
