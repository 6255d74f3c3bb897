/f3/observer:
  ros__parameters:
    wait_for_start: false
    robot: f3
    parent: f1
    observer_type: parent_velocity
    epsilon: 0.04
    rate: 100.0
    separation: 0.6403124237432849
    bearing: 2.2455372690184494
    offset: 0.6
    v_bound: 1.7999999999999998
    w_bound: 3.5999999999999996
    sigma_bound: 9.05
    parent_timeout: 0.35
    pose_rate: 100.0
    jump_speed: 1.511180339887499
    jump_turn_rate: 3.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
