# The paper's V formation (Yousuf 2019, section 4.4.2), with the errata of docs/control.md applied:
# L = (0.3, 0.5, 100 deg), d = 0.6 m, a = 0.11, k1 = k2 = 8, no k3 term, 480 deg == 120 deg.
# Digraph: leader -> f1, leader -> f2, f1 -> f3, f2 -> f4.  Angles in degrees, everything else SI.
# Unlimited actuators, as in the paper: the transient commands up to ~600 m/s (F4), so this file is for the
# headless reference and the paper's figures; the fleet scenario with limits is config/v_formation.yaml.
duration: 30.0              # s
feedback: state             # state | output
leader:
  name: leader
  pose: [0.3, 0.5, 100.0]   # x [m], y [m], heading [deg]
  trajectory: {type: paper_sine}   # v0 = 1 + sin(0.005 pi t), w0 = 0.1 sin(0.02 pi t)
followers:
  - {name: f1, parent: leader, separation: 1.0, bearing: 240.0, pose: [2.5666, -1.7, 90.0]}
  - {name: f2, parent: leader, separation: 2.0, bearing: 120.0, pose: [1.5, 3.0, 0.0]}
  - {name: f3, parent: f1, separation: 1.0, bearing: 240.0, pose: [-0.5331, -2.5026, 45.0]}
  - {name: f4, parent: f2, separation: 2.0, bearing: 120.0, pose: [-1.1356, 1.1, 30.0]}
controller:
  type: ism                 # ism (paper, body frame) | ism_world | desai (baseline)
  offset: 0.6               # d [m], offset point ahead of the axle
  k: [8.0, 8.0]             # K = diag(k1, k2) [1/s]
  switching_gain: 0.11      # a [m/s] > sup |eta|
  boundary_layer: 0.05      # eps [m]
  reaching_gain: 20.0       # q [1/s]; 0 = the paper's law (tuned for 100 Hz sampling: docs/control.md)
  damping: 0.05             # delta [m], damped inverse of G near ex = -d
  anti_windup_tau: 0.05     # s, used only when limits clip the command
  rate: 100.0               # Hz
observer:                   # used when feedback: output
  type: extended            # extended (HGO on the error, poses only) | parent_velocity (HGO on the parent)
  epsilon: 0.01             # s, observer time scale (poles at -1/epsilon)
limits: {v_max: null, w_max: null}   # null = unlimited [m/s, rad/s]
disturbance: {type: paper, robots: followers}
noise: {position_std: 0.0, heading_std: 0.0, seed: 1}   # m, deg
simulation: {plant_dt: 0.001, publish_rate: 100.0}    # s, Hz
watchdog: {cmd_timeout: 0.35, parent_timeout: 0.35}   # s: a robot stops within 0.5 s of its commands or its parent going silent
recording: {enabled: true, exclude: ''}
