"""CPU per received message of rclpy's executors, as a node process here spins them.

    PYTHONPATH=. .venv/bin/python bench/bench_executor.py [--seconds 5]

A publisher process sends 3 Pose2D topics and 1 Odometry topic at 100 Hz (a controller's inputs in
output feedback, roughly); a subscriber process receives them with a 20 ms watchdog timer, spun by
`nmr_formation.nodes.process.spin` with the SingleThreadedExecutor, then with the EventsExecutor
(NMR_FORMATION_EXECUTOR).  Printed: messages received in the window and the subscriber's CPU time per
message (user + system, from getrusage).  Run on its own ROS domain, with the fleet's Fast DDS profile.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOPICS = 3
RATE = 100.0
WARMUP = 2.0       # s before the measured window


def publisher(seconds: float) -> None:
    import rclpy
    from geometry_msgs.msg import Pose2D
    from nav_msgs.msg import Odometry
    rclpy.init()
    node = rclpy.create_node('bench_executor_pub')
    poses = [node.create_publisher(Pose2D, f'pose{i}', 10) for i in range(TOPICS)]
    odom = node.create_publisher(Odometry, 'odom', 10)

    def tick():
        for pub in poses:
            pub.publish(Pose2D(x=1.0))
        odom.publish(Odometry())
    node.create_timer(1.0 / RATE, tick)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()


def subscriber(seconds: float) -> None:
    import rclpy
    from geometry_msgs.msg import Pose2D
    from nav_msgs.msg import Odometry

    from nmr_formation.nodes.process import StopRequest, spin
    rclpy.init()
    node = rclpy.create_node('bench_executor_sub')
    count = [0]

    def on_msg(msg):
        count[0] += 1
    for i in range(TOPICS):
        node.create_subscription(Pose2D, f'pose{i}', on_msg, 10)
    node.create_subscription(Odometry, 'odom', on_msg, 10)
    node.create_timer(0.02, lambda: None)
    stop = StopRequest()
    marks = {}
    t0 = time.monotonic()

    def clock():                  # marks the window's start and end; the end also stops the spin loop
        elapsed = time.monotonic() - t0
        if 'start' not in marks and elapsed >= WARMUP:
            marks['start'] = (resource.getrusage(resource.RUSAGE_SELF), count[0])
        elif 'start' in marks and elapsed >= seconds:
            marks['end'] = (resource.getrusage(resource.RUSAGE_SELF), count[0])
            stop.signal = 0
    node.create_timer(0.1, clock)
    spin(node, stop)
    (r0, c0), (r1, c1) = marks['start'], marks['end']
    cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    n = c1 - c0
    print(f'{os.environ.get("NMR_FORMATION_EXECUTOR", "events"):>7}: {n:5d} messages, '
          f'{cpu / n * 1e6:6.0f} us CPU per message' if n else 'no messages received')
    node.destroy_node()
    rclpy.try_shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--seconds', type=float, default=5.0, help='measured window [s]')
    ap.add_argument('--role', choices=['pub', 'sub'], help=argparse.SUPPRESS)
    a = ap.parse_args()
    total = WARMUP + a.seconds
    if a.role == 'pub':
        publisher(total + 1.5)
        return 0
    if a.role == 'sub':
        subscriber(total)
        return 0
    from nmr_formation.orchestrator import child_env, pick_domain_id
    print(f'bench_executor: {TOPICS} Pose2D + 1 Odometry topics at {RATE:g} Hz into one subscriber process, '
          f'{a.seconds:g} s window')
    for kind in ('single', 'events'):
        env = child_env(pick_domain_id())
        env['NMR_FORMATION_EXECUTOR'] = kind
        cmd = [sys.executable, __file__, '--seconds', str(a.seconds), '--role']
        pub = subprocess.Popen(cmd + ['pub'], env=env)
        subprocess.run(cmd + ['sub'], env=env, check=False)
        pub.wait()
    return 0


if __name__ == '__main__':
    sys.exit(main())
