/f1/sim:
  ros__parameters:
    wait_for_start: false
    robot: f1
    initial_pose: [0.011821624700256656, -0.5495363036740647, 1.198161144618048]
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
