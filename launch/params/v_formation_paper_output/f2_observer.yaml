/f2/observer:
  ros__parameters:
    wait_for_start: false
    robot: f2
    parent: leader
    observer_type: extended
    epsilon: 0.01
    rate: 100.0
    separation: 2.0
    bearing: 2.0943951023931953
    offset: 0.6
    v_bound: 100.0
    w_bound: 100.0
    sigma_bound: 300.0
    parent_timeout: 0.35
    pose_rate: 100.0
    jump_speed: 0.0
    jump_turn_rate: 0.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
