/f3/sim:
  ros__parameters:
    wait_for_start: false
    robot: f3
    initial_pose: [-0.17229740617955835, -2.0908008636308386, 1.6227307150809336]
    plant_dt: 0.001
    publish_rate: 100.0
    v_max: 1.5
    w_max: 3.0
    disturbance: paper
    disturbance_amplitude: 1.0
    noise_position_std: 0.0
    noise_heading_std: 0.0
    noise_seed: 4
    cmd_timeout: 0.35
