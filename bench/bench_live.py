"""The control latency of a run with and without the live view (`run --foxglove` and a connected client).

    PYTHONPATH=. .venv/bin/python bench/bench_live.py [--pairs 2] [--duration 8] [--compose node] [--out DIR]

Runs config/v_formation.yaml (state feedback, wall clock) alternately without `--foxglove` and with it, a
Foxglove WebSocket client subscribed to every channel for the whole run, and prints per run the median and
p90 of `publish_to_applied` over all followers (bench_stack.latency: own measurement published -> command
applied in the sim), the messages the client received, and the load average.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

from bench_stack import latency  # noqa: E402
from nmr_formation.live import HOST  # noqa: E402
from nmr_formation.scenario import load_scenario  # noqa: E402

SCENARIO = ROOT / 'config' / 'v_formation.yaml'


def client(port: int, stop: threading.Event, counts: dict) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    ws = None
    while ws is None and not stop.is_set():
        try:
            ws = connect(f'ws://{HOST}:{port}', subprotocols=['foxglove.sdk.v1'], max_size=None)
        except OSError:
            time.sleep(0.2)
    subscribed = set()
    while not stop.is_set():
        try:
            msg = ws.recv(timeout=0.2)
        except TimeoutError:
            continue
        except ConnectionClosed:
            break
        if isinstance(msg, str):
            op = json.loads(msg)
            if op.get('op') == 'advertise':
                new = [{'id': ch['id'], 'channelId': ch['id']} for ch in op['channels'] if ch['id'] not in subscribed]
                subscribed.update(s['id'] for s in new)
                if new:
                    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': new}))
        else:
            counts['messages'] = counts.get('messages', 0) + 1
    ws.close()


def one(out: Path, duration: float, port: int | None, compose: str = 'node') -> dict:
    cmd = [sys.executable, '-m', 'nmr_formation.cli', 'run', str(SCENARIO), '--feedback', 'state', '--duration',
           str(duration), '--out', str(out), '--no-progress', '--compose', compose] + \
        (['--foxglove', str(port)] if port else [])
    counts, stop = {}, threading.Event()
    thread = threading.Thread(target=client, args=(port, stop, counts), daemon=True) if port else None
    if thread:
        thread.start()
    load0 = os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    stop.set()
    if thread:
        thread.join(5)
    if proc.returncode != 0:
        raise SystemExit(proc.stdout + proc.stderr)
    lat = latency(load_scenario(SCENARIO).with_overrides(feedback='state'), out / 'v_formation')
    values = np.concatenate([np.array(r['publish_to_applied']) for r in lat.values()]) * 1e3
    busy = json.loads((out / 'run.json').read_text()).get('cpu_busy')
    return {'median_ms': float(np.median(values)), 'p90_ms': float(np.percentile(values, 90)),
            'updates': int(values.size), 'client_messages': counts.get('messages', 0),
            'load': (load0, os.getloadavg()[0]), 'cpu_busy': busy}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--pairs', type=int, default=2)
    p.add_argument('--duration', type=float, default=8.0)
    p.add_argument('--out', type=Path, default=ROOT / 'out' / f'bench_live-{time.strftime("%Y%m%d-%H%M%S")}')
    p.add_argument('--port', type=int, default=18765)
    p.add_argument('--compose', default='node', help="run --compose (node, robot, fleet[:K])")
    a = p.parse_args()
    for i in range(a.pairs):
        for live in (False, True):
            r = one(a.out / f'{i}_{"live" if live else "plain"}', a.duration, a.port if live else None, a.compose)
            print(f'{"with live view + client" if live else "without live view      "}: publish -> applied '
                  f'median {r["median_ms"]:.2f} ms, p90 {r["p90_ms"]:.2f} ms over {r["updates"]} updates; '
                  f'client got {r["client_messages"]} messages; cores {100 * (r["cpu_busy"] or 0):.0f} % busy, '
                  f'load average {r["load"][0]:.1f} -> {r["load"][1]:.1f}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
