/robot/stabilizer:
  ros__parameters:
    wait_for_start: false
    robot: robot
    k0: 5.0
    eps0: 0.5
    lam: 6.0
    a: 6.0
    phi: 0.05
    rate: 100.0
    pose_rate: 100.0
    jump_speed: 0.0
    jump_turn_rate: 0.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
    v_max: 0.0
    w_max: 0.0
    pose_timeout: 0.35
