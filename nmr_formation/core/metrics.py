"""Convergence metrics shared by the headless simulator, the recorder summary and the analysis tool.

The error of a follower is the offset-point position error |(ex, ey)| = |P_j^d - P_j| in metres.
`settle_time` is the time after which a signal stays at or below a threshold (None when it never does).
"""
from __future__ import annotations

import math

import numpy as np

SETTLE_ABS = 0.01        # m, the "1 cm" criterion
SETTLE_REL = 0.05        # 5 % of the initial error


def settle_time(t, err, threshold: float):
    """First time after which err <= threshold for the rest of the record; None if it ends above it."""
    t = np.asarray(t, dtype=float)
    err = np.asarray(err, dtype=float)
    if err.size == 0:
        return None
    above = np.flatnonzero(~(err <= threshold))         # NaN counts as above
    if above.size == 0:
        return float(t[0])
    last = above[-1]
    if last == err.size - 1:
        return None
    return float(t[last + 1])


def follower_summary(t, ex, ey, v, w, parent: str) -> dict:
    """The per-follower record of summary.json."""
    t = np.asarray(t, dtype=float)
    err = np.hypot(np.asarray(ex, dtype=float), np.asarray(ey, dtype=float))
    e0 = float(err[0]) if err.size else math.nan
    return {
        'parent': parent,
        'initial_error_m': e0,
        'settle_5pct_s': settle_time(t, err, SETTLE_REL * e0),
        'settle_1cm_s': settle_time(t, err, SETTLE_ABS),
        'final_error_m': float(err[-1]) if err.size else math.nan,
        'rms_error_m': float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan,
        'peak_v': float(np.max(np.abs(v))) if len(v) else 0.0,
        'peak_w': float(np.max(np.abs(w))) if len(w) else 0.0,
    }


def steady_error(t, ex, ey, window: float = 5.0) -> float:
    """max |e| over the last `window` seconds."""
    t = np.asarray(t, dtype=float)
    err = np.hypot(np.asarray(ex), np.asarray(ey))
    return float(np.max(err[t >= t[-1] - window]))


def build_summary(feedback: str, parents: dict, t, columns: dict, task: str = 'formation') -> dict:
    """summary.json from time series: columns holds '<name>.e_x', '<name>.e_y', '<name>.v', '<name>.w'.

    `parents` maps each controlled robot to its parent (the reference for single-robot tasks).
    """
    key = 'followers' if task == 'formation' else 'robots'
    out = {'feedback': feedback, 'task': task, key: {}}
    for name, parent in parents.items():
        out[key][name] = follower_summary(t, columns[f'{name}.e_x'], columns[f'{name}.e_y'],
                                          columns[f'{name}.v'], columns[f'{name}.w'], parent)
    return out
