/recorder:
  ros__parameters:
    exclude: ^/rosout$
    expected_topics: [/diagnostics, /f1/cmd_vel, /f1/cmd_vel_out, /f1/formation/error,
      /f1/formation/sliding, /f1/odom, /f1/pose, /f2/cmd_vel, /f2/cmd_vel_out, /f2/formation/error,
      /f2/formation/sliding, /f2/odom, /f2/pose, /f3/cmd_vel, /f3/cmd_vel_out, /f3/formation/error,
      /f3/formation/sliding, /f3/odom, /f3/pose, /f4/cmd_vel, /f4/cmd_vel_out, /f4/formation/error,
      /f4/formation/sliding, /f4/odom, /f4/pose, /formation/scenario, /formation/start,
      /leader/cmd_vel, /leader/cmd_vel_out, /leader/odom, /leader/pose, /leader/reference]
