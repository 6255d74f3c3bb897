# Section 3.2: one unicycle tracks a reference on a circle (v_r = 1 m/s, w_r = 0.5 rad/s, R = 2 m, from the
# origin), starting at p(0) = [2 m, 1 m, 1 rad].  Surfaces s1 = e_x, s2 = e_th + atan(v_r e_y).
task: tracking
duration: 20.0
robot: {name: robot, pose: [2.0, 1.0, 57.29577951308232]}
reference:
  pose: [0.0, 0.0, 0.0]
  trajectory: {type: circle, v: 1.0, w: 0.5}
tracker: {k1: 8.0, k2: 8.0, phi: 1.0, d_min: 0.5, rate: 100.0}
disturbance: {type: none}
simulation: {plant_dt: 0.001, publish_rate: 100.0}
