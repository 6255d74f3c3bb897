/robot/tracker:
  ros__parameters:
    wait_for_start: false
    robot: robot
    k1: 8.0
    k2: 8.0
    phi: 1.0
    d_min: 0.5
    rate: 100.0
    pose_rate: 100.0
    reference_pose: [0.0, 0.0, 0.0]
    trajectory: circle
    trajectory_params: '{"v": 1.0, "w": 0.5}'
    jump_speed: 0.0
    jump_turn_rate: 0.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
    v_max: 0.0
    w_max: 0.0
    pose_timeout: 0.35
