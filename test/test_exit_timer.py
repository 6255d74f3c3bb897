"""nodes.exit_timer: the stop watchdog fires even while the main thread holds the GIL in a C call, which is
how a node hangs in rclpy's destroy_node now and then (a Python threading.Timer cannot fire then)."""
import subprocess
import sys
import time

# The main thread holds the GIL for 30 s: libc's sleep called through ctypes.PyDLL, which keeps the GIL.
HUNG_CHILD = '''
import ctypes, sys, threading, os
from nmr_formation.nodes import exit_timer
assert exit_timer.arm({seconds}, {code})
python_timer = threading.Timer(0.1, lambda: os._exit(99))   # needs the GIL: must not get to run
python_timer.daemon = True
python_timer.start()
ctypes.PyDLL(None).sleep(30)
sys.exit(98)
'''


def run_child(seconds: float, code: int) -> tuple[int, float, str]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, '-c', HUNG_CHILD.format(seconds=seconds, code=code)],
                          capture_output=True, text=True, timeout=60)
    return proc.returncode, time.monotonic() - t0, proc.stderr


def test_native_timer_exits_with_status_0_while_gil_is_held():
    rc, elapsed, err = run_child(1.0, 0)
    assert rc == 0, err
    assert elapsed < 25.0, f'exited only after {elapsed:.1f} s: the timer did not fire during the hang'
    # faulthandler's dump, written just before: where the main thread hung (line 8 of the child: the sleep)
    assert err.startswith('Timeout ('), err
    assert 'File "<string>", line 8 in <module>' in err, err


def test_native_timer_exits_with_the_given_status():
    rc, _, err = run_child(0.5, 3)
    assert rc == 3, err


# A node whose close() (what it must save, as the recorder's bag) takes longer than the stop deadline.
SLOW_CLOSE_CHILD = '''
import pathlib, sys, time
from nmr_formation.nodes import process
from nmr_formation.nodes.common import ShellNode

class SlowClose(ShellNode):
    def __init__(self):
        super().__init__('slow_close')
        self.create_timer(0.05, lambda: pathlib.Path({started!r}).touch())

    def close(self):
        time.sleep(process.STOP_DEADLINE + 1.0)
        pathlib.Path({saved!r}).write_text('saved')

process.run_node(SlowClose)
'''


def test_close_runs_to_its_end_past_the_stop_deadline(tmp_path):
    """SIGINT arms the stop deadline (a node hung in a callback still exits); once close() has begun it has
    its own, longer one: a close() slower than the stop deadline is not cut short (a recorder finalizing its
    bag on a loaded machine was, and exited 0 with the bag unfinished)."""
    import os
    import signal
    from nmr_formation.nodes import process
    from nmr_formation.orchestrator import child_env, pick_domain_id
    assert process.CLOSE_DEADLINE > process.STOP_DEADLINE + 1.0
    started, saved = tmp_path / 'started', tmp_path / 'saved'
    env = child_env(pick_domain_id())
    proc = subprocess.Popen([sys.executable, '-c', SLOW_CLOSE_CHILD.format(started=str(started), saved=str(saved))],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 30
    while not started.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert started.exists(), proc.communicate()[0]
    os.kill(proc.pid, signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert saved.read_text() == 'saved', out
