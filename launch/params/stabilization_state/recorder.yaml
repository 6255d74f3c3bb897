/recorder:
  ros__parameters:
    exclude: ^/rosout$
    expected_topics: [/diagnostics, /formation/scenario, /formation/start, /robot/cmd_vel,
      /robot/cmd_vel_out, /robot/odom, /robot/pose, /robot/stabilizer/error]
