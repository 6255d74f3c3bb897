"""Shared fixtures: the repository on sys.path, DDS kept on this machine, and the stack launcher."""
import contextlib
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
for path in (str(ROOT), str(ROOT / 'test')):
    if path not in sys.path:
        sys.path.insert(0, path)
# Whatever ROS test in this process talks to DDS: only on this machine, never on the shared domain 0.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)
from nmr_formation.orchestrator import use_fleet_transport  # noqa: E402
use_fleet_transport(os.environ)                  # the Fast DDS profile the orchestrator's children use


@pytest.fixture
def launch_stack(tmp_path):
    """launch_stack(scenario, **launched_kwargs) -> StackHandle; every stack is shut down at teardown.

    `scenario` is a path (relative to the repo allowed), a dict or a Scenario; see test/launch_harness.py.
    """
    from launch_harness import launched
    with contextlib.ExitStack() as stacks:
        counter = iter(range(1000))

        def launch(scenario, **kwargs):
            return stacks.enter_context(launched(scenario, tmp_path / f'stack{next(counter)}', **kwargs))
        yield launch
