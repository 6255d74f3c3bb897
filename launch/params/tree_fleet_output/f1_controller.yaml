/f1/controller:
  ros__parameters:
    wait_for_start: false
    robot: f1
    parent: leader
    separation: 0.4
    bearing: 3.141592653589793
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
    feedback: output
    observer_type: parent_velocity
    v_max: 1.5
    w_max: 3.0
    parent_timeout: 0.35
    pose_rate: 100.0
    jump_speed: 1.511180339887499
    jump_turn_rate: 3.0
    jump_slack: 0.02
    jump_heading_slack: 0.02
