/f3/controller:
  ros__parameters:
    wait_for_start: false
    robot: f3
    parent: f1
    separation: 1.0
    bearing: 4.1887902047863905
    offset: 0.6
    law: ism
    k: [8.0, 8.0]
    switching_gain: 0.11
    boundary_layer: 0.05
    reaching_gain: 20.0
    damping: 0.05
    anti_windup_tau: 0.05
    desai_k: [8.0, 8.0]
    rate: 100.0
    feedback: state
    observer_type: extended
    v_max: 0.0
    w_max: 0.0
    parent_timeout: 0.35
    pose_rate: 100.0
    jump_speed: 0.0
    jump_turn_rate: 0.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
