"""The paper's figures of a recorded run (matplotlib, Agg; no pyplot state): paths, errors, inputs, sliding
surfaces and the state- vs output-feedback comparison, each written as a PNG."""
from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import numpy as np

from ..core.metrics import SETTLE_ABS, SETTLE_REL
from .claims import fmt_settle
from .reconstruction import OBSERVER_SKIP_S, RunData

def new_figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def robot_colors(names):
    from matplotlib import colormaps
    cmap = colormaps['tab10']
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def save_png(fig, path: Path) -> Path:
    fig.savefig(path, format='png')
    return path


def _snapshot_times(t: np.ndarray) -> List[float]:
    span = float(t[-1] - t[0])
    step = next((s for s in (0.5, 1, 2, 2.5, 5, 10, 15, 20, 30, 60, 120, 300) if s >= span / 6), span / 6)
    times = list(np.arange(t[0], t[-1] + 1e-9, step))
    if t[-1] - times[-1] > 0.25 * step:
        times.append(float(t[-1]))
    return times


def triangle(x, y, th, size):
    pts = np.array([[1.0, 0.0], [-0.6, 0.55], [-0.6, -0.55]]) * size
    c, s = math.cos(th), math.sin(th)
    return np.column_stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]])


def plot_paths(run: RunData, path: Path) -> Path:
    from matplotlib.patches import Polygon
    fig = new_figure(8, 7)
    ax = fig.add_subplot(1, 1, 1)
    c = run.columns
    names = list(run.robots) + (['reference'] if 'reference.x' in c else [])
    colors = robot_colors(names)
    xs = np.concatenate([c[f'{r}.x'][np.isfinite(c[f'{r}.x'])] for r in names])
    ys = np.concatenate([c[f'{r}.y'][np.isfinite(c[f'{r}.y'])] for r in names])
    size = max(0.025 * max(np.ptp(xs), np.ptp(ys), 1e-3), 0.08)
    for r in names:
        ax.plot(c[f'{r}.x'], c[f'{r}.y'], color=colors[r], lw=1.2, label=r)
    snaps = _snapshot_times(run.t)
    for ts in snaps:
        k = int(np.argmin(np.abs(run.t - ts)))
        for child, parent in run.parents.items():
            if parent in run.robots:
                ax.annotate('', xy=(c[f'{child}.x'][k], c[f'{child}.y'][k]),
                            xytext=(c[f'{parent}.x'][k], c[f'{parent}.y'][k]),
                            arrowprops=dict(arrowstyle='->', color='0.45', lw=0.8, ls='--', shrinkA=2, shrinkB=2))
        for r in names:
            x, y, th = c[f'{r}.x'][k], c[f'{r}.y'][k], c[f'{r}.theta'][k]
            if np.isfinite(x) and np.isfinite(y) and np.isfinite(th):
                ax.add_patch(Polygon(triangle(x, y, th, size), closed=True, facecolor=colors[r],
                                     edgecolor='k', lw=0.5, alpha=0.9))
        ax.text(c[f'{run.leader}.x'][k], c[f'{run.leader}.y'][k] + 1.8 * size, f't={ts:.3g}s', fontsize=7,
                ha='center', color='0.3')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('X [m]')
    ax.set_ylabel('Y [m]')
    ax.set_title(f'{run.name}: X-Y paths ({run.feedback} feedback); snapshots and digraph edges parent->child')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def plot_errors(run: RunData, follower: str, summary_row: dict, path: Path) -> Path:
    fig = new_figure(8, 6.5)
    ax1, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    c, t = run.columns, run.t
    rec = run.recorded.get(f'{follower}.error')
    for q, k, col in (('e_x', 'x', 'C0'), ('e_y', 'y', 'C1'), ('e_theta', 'z', 'C2')):
        unit = 'rad' if q == 'e_theta' else 'm'
        ax1.plot(t, c[f'{follower}.{q}'], color=col, lw=1.3, label=f'{q} [{unit}] (from poses)')
        if rec is not None:
            ax1.plot(rec.t, rec[k], color=col, lw=0.8, ls=':', alpha=0.9, label=f'{q} (controller)')
    ax1.axhline(0.0, color='k', lw=0.5)
    ax1.set_ylabel('error')
    ax1.set_title(f'{follower} (parent {run.parents[follower]}): offset-point error, {run.feedback} feedback')
    ax1.legend(fontsize=7, ncol=2)
    ax1.grid(True, alpha=0.3)
    err = np.hypot(c[f'{follower}.e_x'], c[f'{follower}.e_y'])
    ax2.semilogy(t, np.maximum(err, 1e-12), color='k', lw=1.2, label='|e|')
    ax2.axhline(SETTLE_ABS, color='C3', ls='--', lw=0.9, label='1 cm')
    e0 = summary_row['initial_error_m']
    if np.isfinite(e0) and e0 > 0:
        ax2.axhline(SETTLE_REL * e0, color='C4', ls='--', lw=0.9, label='5 % of |e(0)|')
    for key, col in (('settle_1cm_s', 'C3'), ('settle_5pct_s', 'C4')):
        if summary_row[key] is not None:
            ax2.axvline(summary_row[key], color=col, lw=0.8, alpha=0.7)
    ax2.set_xlabel('t [s]')
    ax2.set_ylabel('|e| [m]')
    ax2.set_title(f"t5% = {fmt_settle(summary_row['settle_5pct_s'])}, t1cm = {fmt_settle(summary_row['settle_1cm_s'])}",
                  fontsize=9)
    ax2.legend(fontsize=7)
    ax2.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def plot_inputs(run: RunData, path: Path) -> Path:
    fig = new_figure(10, 7)
    colors = robot_colors(run.robots)
    c, t = run.columns, run.t
    late = t >= t[0] + OBSERVER_SKIP_S
    for col, (q, label) in enumerate((('v', 'v [m/s]'), ('w', 'w [rad/s]'))):
        top, bottom = fig.add_subplot(2, 2, 1 + col), fig.add_subplot(2, 2, 3 + col)
        for r in run.robots:
            top.plot(t, c[f'{r}.{q}'], color=colors[r], lw=1.0, label=r)
            if late.any():
                bottom.plot(t[late], c[f'{r}.{q}'][late], color=colors[r], lw=1.0, label=r)
        top.set_title(f'{label} (applied, from odom)')
        bottom.set_title(f'{label} after t = {OBSERVER_SKIP_S:g} s')
        for ax in (top, bottom):
            ax.set_xlabel('t [s]')
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        top.legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path)


def plot_sliding(run: RunData, path: Path) -> Optional[Path]:
    followers = [f for f in run.parents if np.isfinite(run.columns[f'{f}.s_x']).any()]
    if not followers:
        return None
    fig = new_figure(9, 6)
    colors = robot_colors(run.robots)
    for i, q in enumerate(('s_x', 's_y')):
        ax = fig.add_subplot(2, 1, i + 1)
        for f in followers:
            s = run.recorded.get(f'{f}.sliding') or run.recorded.get(f'{f}.tracking_sliding')
            ax.plot(s.t, s['x' if q == 's_x' else 'y'], color=colors[f], lw=1.0, label=f)
        ax.axhline(0.0, color='k', lw=0.5)
        ax.set_ylabel(f'{q} [m]')
        ax.set_xlabel('t [s]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.axes[0].set_title(f'{run.name}: sliding surfaces (recorded formation/sliding)')
    fig.tight_layout()
    return save_png(fig, path)


def plot_compare(runs: List[RunData], path: Path) -> Path:
    followers = [f for f in runs[0].parents if all(f in r.parents for r in runs)]
    n = max(len(followers), 1)
    fig = new_figure(11, 2.6 * n + 0.6)
    horizon = min(float(runs[0].t[-1]), 3.0)
    for i, f in enumerate(followers):
        left, right = fig.add_subplot(n, 2, 2 * i + 1), fig.add_subplot(n, 2, 2 * i + 2)
        for j, run in enumerate(runs):
            col = f'C{j}'
            label = f'{run.feedback[:1].upper()}F {run.name}'
            keep = run.t <= horizon
            left.plot(run.t[keep], run.columns[f'{f}.e_x'][keep], color=col, lw=1.2, label=f'e_x {label}')
            left.plot(run.t[keep], run.columns[f'{f}.e_y'][keep], color=col, lw=1.0, ls='--', label=f'e_y {label}')
            err = np.hypot(run.columns[f'{f}.e_x'], run.columns[f'{f}.e_y'])
            right.semilogy(run.t, np.maximum(err, 1e-12), color=col, lw=1.0, label=label)
        right.axhline(SETTLE_ABS, color='k', ls=':', lw=0.8)
        left.set_ylabel(f'{f} [m]')
        left.grid(True, alpha=0.3)
        right.grid(True, which='both', alpha=0.3)
        if i == 0:
            left.set_title(f'e_x (solid), e_y (dashed), first {horizon:g} s')
            right.set_title('|e| (dotted: 1 cm)')
            left.legend(fontsize=6)
            right.legend(fontsize=6)
        if i == n - 1:
            left.set_xlabel('t [s]')
            right.set_xlabel('t [s]')
    fig.suptitle('state vs output feedback: offset-point errors')
    fig.tight_layout()
    return save_png(fig, path)


