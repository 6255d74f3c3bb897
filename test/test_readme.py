"""The README's "Using it" commands, run one after another as a user types them, all exit 0.

The block is read from README.md (so the test follows the README), and run by bash with `set -e` in an
empty directory that holds only `config/` and `.venv` (links to the repository's and to this
interpreter's environment), so that its `out/` lands there; the replay publishes on a domain of its own.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from nmr_formation.orchestrator import pick_domain_id, use_fleet_transport

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 900.0            # s: two 20 s runs with start-up, analysis and a replay at rate 2


def using_it_commands() -> str:
    text = (ROOT / 'README.md').read_text()
    section = text.split('## Using it', 1)[1]
    block = re.search(r'```sh\n(.*?)```', section, re.S)
    assert block, 'README.md: no ```sh block under "## Using it"'
    return block.group(1)


def test_readme_using_it_commands_all_exit_0(tmp_path):
    script = using_it_commands()
    assert 'nmr-formation run' in script and 'nmr-formation analyze' in script
    (tmp_path / 'config').symlink_to(ROOT / 'config')
    (tmp_path / '.venv').symlink_to(Path(sys.prefix))
    env = dict(os.environ, ROS_DOMAIN_ID=str(pick_domain_id()), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.pop('PYTHONPATH', None)            # the commands the venv installed, as the user has them
    env.pop('VIRTUAL_ENV', None)
    use_fleet_transport(env)
    proc = subprocess.run(['bash', '-e', '-c', script], cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, f'stdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}'
    assert 'Traceback' not in proc.stdout + proc.stderr
    for line in script.splitlines():
        out = re.search(r'--out (\S+)', line)
        if out:
            assert (tmp_path / out.group(1)).is_dir(), f'{line}: wrote nothing to {out.group(1)}'
