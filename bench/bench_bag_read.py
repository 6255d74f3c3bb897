"""Benchmark of bag reading: CPU time of `bag_info` and of a raw full iteration (`read_bag(path, raw=True)`,
which indexes the file first) on a closed bag and on the same bag cut at 60 % (no footer, no metadata.yaml).

The bag is the paper's V formation, state feedback, made with test/bagfactory.py (120 s: ~289k messages,
13.5 MB, 1 MB zstd chunks).  Best of three CPU times (time.process_time: the machine is shared).
Run: python bench/bench_bag_read.py [--duration 120]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

import bagfactory  # noqa: E402
from nmr_formation.bag import bag_info, bag_status, read_bag, storage_path  # noqa: E402


def best_cpu(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=120.0, help='recorded seconds (default 120)')
    args = parser.parse_args()
    if not 0 < args.duration <= 600:
        parser.error('--duration must be in (0, 600] s')
    with tempfile.TemporaryDirectory() as tmp:
        made = bagfactory.write_bag(Path(tmp, 'big'), duration=args.duration)
        data = Path(made.file).read_bytes()
        cut = Path(tmp, 'cut')
        cut.mkdir()
        Path(storage_path(cut)).write_bytes(data[:len(data) * 6 // 10])
        for name, path in (('closed', made.path), ('cut at 60 %', str(cut))):
            messages = bag_status(path).messages
            info = best_cpu(lambda: bag_info(path))
            full = best_cpu(lambda: sum(1 for _ in read_bag(path, raw=True)))
            print(f'{name}: {messages} messages, {os.path.getsize(storage_path(path)) / 1e6:.1f} MB: '
                  f'bag_info {info:.2f} s CPU, read_bag(raw) {full:.2f} s CPU')
    return 0


if __name__ == '__main__':
    sys.exit(main())
