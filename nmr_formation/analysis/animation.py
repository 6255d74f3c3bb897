"""The top of the report: an animation of the run and a one-screen summary.

`write_animation(run, path)` draws the recorded run as a GIF (matplotlib's PillowWriter): the top view on
the whole run's extent, each robot a triangle along its heading, each follower's desired slot (the pose
`core.formation.desired_pose` gives from the parent's recorded pose: a dashed outline, a dot on the desired
offset point), the digraph edges parent -> child, trails, and a clock.  The work is bounded up front
(`frame_times`): FPS frames per second of run time, at most MAX_FRAMES (a longer run plays faster; the clock
shows run time).  Frames are quantized on arrival to one small fixed palette, so the file stays small
(0.27 MB for a 30 s V formation run of test/bagfactory.py) and the frames held in memory are 1 byte per pixel.

A truncated recording animates what exists: the grid of `reconstruction.load_run` ends where the data end, a
robot with no pose at an instant is not drawn, and the clock says where the recording stops.

`report_head(run, summary, claims, out)` writes the animation and the settle-time bar chart and returns the
report blocks that open report.html: the animation, then the summary (which claims held, the settle time
of each follower against the claim's limit, the worst follower) before the detailed tables.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

from ..core.formation import desired_offset_point, desired_pose
from ..core.metrics import SETTLE_ABS
from .claims import NOT_JUDGED, OF_LIMIT_S, SF_LIMIT_S, worst_settle
from .extent import describe_extent
from .figures import new_figure, robot_colors, save_png, triangle
from .reconstruction import RunData

ANIMATION = 'animation.gif'          # the file analyze writes beside report.html
SETTLE_CHART = 'settle_times.png'
FPS = 10                             # frames per second of run time (and of playback)
MAX_FRAMES = 400                     # the bound: a run longer than MAX_FRAMES / FPS s plays faster
FIG_SIZE = (5.4, 4.0)                # inches at DPI: 432 x 320 pixels
DPI = 80


def frame_times(t: np.ndarray, fps: float = FPS, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """The run times drawn: every 1/fps s from the grid's first to its last instant, at most max_frames
    (evenly spread over the run when it is longer)."""
    t0, t1 = float(t[0]), float(t[-1])
    n = int(math.floor((t1 - t0) * fps + 1e-9)) + 1
    if n <= max_frames:
        return t0 + np.arange(n) / fps
    return np.linspace(t0, t1, max_frames)


def _palette(colors: Dict[str, tuple]):
    """A 'P' image holding the palette every frame is mapped to: white, greys, black, each robot's colour
    and its blends with white (antialiased edges, alpha trails)."""
    from PIL import Image
    rgb: List[Tuple[int, int, int]] = [(255, 255, 255), (0, 0, 0)]
    rgb += [(g, g, g) for g in (64, 115, 153, 191, 217, 235)]
    for c in colors.values():
        base = np.array(c[:3]) * 255
        for a in (1.0, 0.75, 0.5, 0.3, 0.15):
            rgb.append(tuple(int(round(a * b + (1 - a) * 255)) for b in base))
    rgb = list(dict.fromkeys(rgb))[:256]
    flat = [v for c in rgb for v in c] + [0, 0, 0] * (256 - len(rgb))
    pal = Image.new('P', (1, 1))
    pal.putpalette(flat)
    return pal


def _writer(fps: float, palette):
    """matplotlib's PillowWriter taking each frame from the canvas as drawn (blitting: the axes, grid and
    legend are rendered once, only the moving artists per frame), quantized to `palette` as it arrives."""
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class _PaletteWriter(PillowWriter):
        def grab_frame(self, **savefig_kwargs):
            canvas = self.fig.canvas
            w, h = canvas.get_width_height()
            frame = Image.frombuffer('RGBA', (w, h), bytes(canvas.buffer_rgba()), 'raw', 'RGBA', 0, 1)
            self._frames.append(frame.convert('RGB').quantize(palette=palette, dither=Image.Dither.NONE))

    return _PaletteWriter(fps=fps)


def write_animation(run: RunData, path, fps: float = FPS, max_frames: int = MAX_FRAMES) -> Path:
    """The run as a GIF at `path`; returns the path.  Frames: `frame_times(run.t, fps, max_frames)`."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon
    path = Path(path)
    c = run.columns
    names = list(run.robots) + (['reference'] if 'reference.x' in c else [])
    colors = robot_colors(names)
    times = frame_times(run.t, fps, max_frames)
    ks = np.clip(np.searchsorted(run.t, times), 0, run.t.size - 1)

    # the slots over the whole run, from the parents' recorded poses (for the extent and the frames)
    slots: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
    for child, parent in run.parents.items():
        geom = run.geometries.get(child)
        if geom is None or parent not in run.robots:
            continue
        pose = np.array([desired_pose((c[f'{parent}.x'][k], c[f'{parent}.y'][k], c[f'{parent}.theta'][k]), geom)
                         for k in ks])
        point = np.array([desired_offset_point((c[f'{parent}.x'][k], c[f'{parent}.y'][k],
                                                c[f'{parent}.theta'][k]), geom) for k in ks])
        slots[child] = (pose, point)

    xs = [c[f'{r}.x'] for r in names] + [s[1][:, 0] for s in slots.values()]
    ys = [c[f'{r}.y'] for r in names] + [s[1][:, 1] for s in slots.values()]
    xs, ys = np.concatenate(xs), np.concatenate(ys)
    good = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = xs[good], ys[good]
    span = max(np.ptp(xs), np.ptp(ys), 1.0)
    size = max(0.03 * span, 0.08)
    pad = 3 * size

    fig = new_figure(*FIG_SIZE)
    fig.set_dpi(DPI)
    ax = fig.add_axes((0.1, 0.1, 0.68, 0.8))
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_aspect('equal', adjustable='box')
    ax.grid(True, color='0.85', lw=0.6)
    ax.tick_params(labelsize=7)
    ax.set_xlabel('X [m]', fontsize=7, labelpad=1)
    ax.set_ylabel('Y [m]', fontsize=7, labelpad=1)
    fig.text(0.5, 0.975, f'{run.name}: {run.task}, {run.feedback} feedback', fontsize=8, ha='center', va='top')

    def moving(artist):
        artist.set_animated(True)
        return artist

    trails = {r: moving(ax.plot([], [], color=colors[r], lw=1.0, alpha=0.5)[0]) for r in names}
    edges = {ch: moving(ax.plot([], [], color='0.6', lw=0.7, ls='--')[0]) for ch in slots}
    slot_shapes = {ch: moving(ax.add_patch(Polygon(np.zeros((3, 2)), closed=True, fill=False,
                                                   edgecolor=colors[ch], lw=0.9, ls='--'))) for ch in slots}
    slot_points = {ch: moving(ax.plot([], [], 'o', color=colors[ch], ms=2.5)[0]) for ch in slots}
    bodies = {r: moving(ax.add_patch(Polygon(np.zeros((3, 2)), closed=True, facecolor=colors[r], edgecolor='k',
                                             lw=0.5))) for r in names}
    clock = moving(fig.text(0.8, 0.86, '', fontsize=8, va='top', family='monospace'))
    end_t = float(run.t[-1])
    if run.recording.get('truncated'):
        fig.text(0.8, 0.78, f'recording ends\nat t = {end_t:.2f} s\n(truncated)', fontsize=7, va='top',
                 color='#b00')
    handles = [Line2D([], [], color=colors[r], marker='^', lw=0, label=r) for r in names]
    if slots:
        handles.append(Line2D([], [], color='0.3', ls='--', lw=0.9, label='desired slot'))
    fig.legend(handles=handles, loc='lower left', bbox_to_anchor=(0.79, 0.1), fontsize=6, frameon=False)
    artists = [*trails.values(), *edges.values(), *slot_shapes.values(), *slot_points.values(),
               *bodies.values(), clock]

    writer = _writer(fps, _palette(colors))
    with writer.saving(fig, str(path), DPI):
        canvas = fig.canvas
        canvas.draw()                                   # the static part, once
        background = canvas.copy_from_bbox(fig.bbox)
        for i, k in enumerate(ks):
            for r in names:
                x, y, th = c[f'{r}.x'], c[f'{r}.y'], c[f'{r}.theta']
                trails[r].set_data(x[ks[:i + 1]], y[ks[:i + 1]])
                ok = bool(np.isfinite(x[k]) and np.isfinite(y[k]) and np.isfinite(th[k]))
                bodies[r].set_visible(ok)
                if ok:
                    bodies[r].set_xy(triangle(x[k], y[k], th[k], size))
            for ch, (pose, point) in slots.items():
                ok = bool(np.all(np.isfinite(pose[i])))
                slot_shapes[ch].set_visible(ok)
                slot_points[ch].set_visible(ok)
                if ok:
                    slot_shapes[ch].set_xy(triangle(*pose[i], size))
                    slot_points[ch].set_data([point[i, 0]], [point[i, 1]])
                par = run.parents[ch]
                edges[ch].set_data([c[f'{par}.x'][k], c[f'{ch}.x'][k]], [c[f'{par}.y'][k], c[f'{ch}.y'][k]])
            clock.set_text(f't = {times[i]:5.1f} s\n  / {end_t:.1f} s')
            canvas.restore_region(background)
            for a in artists:
                fig.draw_artist(a)
            writer.grab_frame()
    return path


def plot_settle_times(run: RunData, summary: dict, path) -> Path:
    """Horizontal bars: each follower's (or robot's) t1cm, hatched past the chart's end when it never settled,
    with the claim's limit (state feedback SF_LIMIT_S, output OF_LIMIT_S) as a line."""
    key = 'followers' if 'followers' in summary else 'robots'
    rows = summary.get(key, {})
    names = list(rows)
    fig = new_figure(6.0, 0.5 + 0.28 * max(len(names), 1))
    ax = fig.add_subplot(1, 1, 1)
    limit = SF_LIMIT_S if run.feedback == 'state' else OF_LIMIT_S
    settled = [v for v in (r.get('settle_1cm_s') for r in rows.values()) if v is not None and math.isfinite(v)]
    end = 1.25 * max(settled + ([limit] if run.task == 'formation' else []) + [0.1])   # 'never' bars reach here
    colors = robot_colors(list(run.robots))
    for i, n in enumerate(names):
        v = rows[n].get('settle_1cm_s')
        never = v is None or not math.isfinite(v)
        ax.barh(i, end if never else v, color='none' if never else colors.get(n, '0.5'),
                edgecolor=colors.get(n, '0.5'), hatch='///' if never else None, height=0.6)
        ax.text(end if never else v, i, ' never' if never else f' {v:.2f} s', va='center', fontsize=7)
    if run.task == 'formation':
        ax.axvline(limit, color='#b00', lw=1.0, ls=':')
        ax.text(limit, len(names) - 0.4, f' claim: < {limit:g} s', color='#b00', fontsize=7, va='bottom')
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, end * 1.15)
    ax.tick_params(axis='x', labelsize=7)
    ax.set_xlabel(f't1cm [s]: |e| <= {SETTLE_ABS * 100:g} cm from then on', fontsize=7)
    ax.grid(True, axis='x', alpha=0.3)
    fig.tight_layout(pad=0.4)
    return save_png(fig, Path(path))


def report_head(run: RunData, summary: dict, claims: List[dict], out) -> Tuple[list, Dict[str, Path]]:
    """(blocks, files): the animation and the one-screen summary that open the report, and what was written
    for them ({'animation': ..., 'settle_times': ...})."""
    out = Path(out)
    files = {'animation': write_animation(run, out / ANIMATION),
             'settle_times': plot_settle_times(run, summary, out / SETTLE_CHART)}
    frames = frame_times(run.t).size
    blocks: list = [('img', files['animation'],
                     f'The run, top view ({frames} frames, {FPS} per s of run time up to {MAX_FRAMES}): robots as '
                     'triangles along their heading, dashed: each follower\'s desired slot, trails, the clock')]
    worst_t, worst = worst_settle(summary)
    lines: list = [('h2', 'Summary'), ('claims', claims)]   # as in the claims section
    if worst is not None:
        lines.append(('p', f"Worst follower: {worst} (parent {summary['followers'][worst]['parent']}), t1cm "
                           + ('never (|e| > 1 cm at the end)' if worst_t == math.inf else f'{worst_t:.3f} s')
                           + f", final |e| {summary['followers'][worst]['final_error_m']:.2e} m."))
    if run.recording.get('truncated'):
        lines.append(('p', f'{describe_extent(run.recording)}; claims the missing data could change are '
                           f'{NOT_JUDGED}.'))
    lines.append(('img', files['settle_times'], 'Settle time t1cm per follower (dotted: the claim\'s limit)'))
    return blocks + lines, files


__all__ = ['ANIMATION', 'FPS', 'MAX_FRAMES', 'SETTLE_CHART', 'frame_times', 'plot_settle_times', 'report_head',
           'write_animation']
