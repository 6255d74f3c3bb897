# The V formation of the fleet: the paper's section 4.4.2 case (errata of docs/control.md applied) on robots
# with actuator limits |v| <= 1.5 m/s, |w| <= 3 rad/s (anti-windup engages while clipped).  This is the main
# scenario: `make demo` runs it distributed, and the distributed run is checked against the headless
# reference on it.  The paper's unlimited case, whose transient commands up to ~600 m/s, is
# config/v_formation_paper.yaml (headless figures and claims; see README "Which scenario runs distributed").
# Digraph: leader -> f1, leader -> f2, f1 -> f3, f2 -> f4.  Angles in degrees, everything else SI.
# The leader's speed swings by +-0.1 m/s instead of the paper's +-1 m/s: with the paper's swing the leader
# reaches 2 m/s and f3 would need more than 1.5 m/s from t = 21.6 s; with this one the ideal V needs at most
# 1.44 m/s (f4) at any time, so the formation holds for any duration (`nmr-formation check` verifies it for
# the run length it is given; core/feasibility.py).
duration: 20.0              # s
feedback: state             # state | output
leader:
  name: leader
  pose: [0.3, 0.5, 100.0]   # x [m], y [m], heading [deg]
  trajectory: {type: paper_sine, v_amplitude: 0.1}   # v0 = 1 + 0.1 sin(0.005 pi t), w0 = 0.1 sin(0.02 pi t)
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
  type: parent_velocity     # the distributed stack's choice: robust to the 10-30 ms jitter of 15 processes
  epsilon: 0.04             # s (the extended HGO at 0.01 diverges in the ROS run; see docs/control.md)
limits: {v_max: 1.5, w_max: 3.0}   # m/s, rad/s; anti-windup engages while clipped
disturbance: {type: paper, robots: followers}
noise: {position_std: 0.0, heading_std: 0.0, seed: 1}   # m, deg
simulation: {plant_dt: 0.001, publish_rate: 100.0}    # s, Hz
watchdog: {cmd_timeout: 0.35, parent_timeout: 0.35}   # s: a robot stops within 0.5 s of its commands or its parent going silent
recording: {enabled: true, exclude: ''}
