# Section 3.1: point stabilisation of one unicycle to the origin by sliding mode on the chained form.
# Start p(0) = [2 m, 1 m, 1 rad = 57.2958 deg].  Gains as corrected in docs/control.md (lam > k0).
task: stabilization
duration: 10.0
robot: {name: robot, pose: [2.0, 1.0, 57.29577951308232]}
stabilizer: {k0: 5.0, eps0: 0.5, lam: 6.0, a: 6.0, phi: 0.05, rate: 100.0}
disturbance: {type: none}
simulation: {plant_dt: 0.001, publish_rate: 100.0}
