/leader/reference:
  ros__parameters:
    wait_for_start: false
    robot: leader
    trajectory: paper_sine
    trajectory_params: '{"v_amplitude": 0.1}'
    rate: 100.0
    v_max: 1.5
    w_max: 3.0
