"""The analysis of a recording written out: `analyze(bag, out, compare)` -> summary.json, timeseries.csv,
the figures, report.md and a self-contained report.html.

The report is a list of blocks (`render_report` names the kinds) rendered by the Jinja2 templates
nmr_formation/templates/report.md.j2 and report.html.j2 (the HTML autoescaped, images embedded as data
URIs).  It opens with the animation and the one-screen summary (`animation.report_head`), then the claims,
each run's tables, the figures, and the message rates, latencies and diagnostics of each run.
"""
from __future__ import annotations

import base64
import functools
import json
import math
import os
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from ..bag import locate_bag
from ..core.metrics import SETTLE_ABS, SETTLE_REL
from .animation import report_head
from .claims import MET, NOT_APPLICABLE, NOT_JUDGED, NOT_MET, evaluate_claims, summary_from_run
from .extent import describe_extent
from .figures import plot_compare, plot_errors, plot_inputs, plot_paths, plot_sliding
from .reconstruction import OBSERVER_SKIP_S, RunData, load_run
from .records import AnalysisError

def _f(x, fmt='.3f', none='never') -> str:
    if x is None:
        return none
    if isinstance(x, float) and not math.isfinite(x):
        return '—' if math.isnan(x) else 'never'
    return format(x, fmt)


def _level_name(level: int) -> str:
    return {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}.get(level, str(level))


def _follower_table(run: RunData, summary: dict):
    key = 'followers' if 'followers' in summary else 'robots'
    headers = ['robot', 'parent', 'e0 [m]', 't5% [s]', 't1cm [s]', 'final [m]', 'rms [m]', 'peak |v| [m/s]',
               'peak |w| [rad/s]', f'peak |v|, |w| after {OBSERVER_SKIP_S:g} s']
    rows = []
    late = run.t >= run.t[0] + OBSERVER_SKIP_S
    for name, r in summary[key].items():
        v, w = run.columns[f'{name}.v'], run.columns[f'{name}.w']
        after = (f'{np.max(np.abs(v[late])):.2f}, {np.max(np.abs(w[late])):.2f}' if late.any() else '—')
        rows.append([name, r['parent'], _f(r['initial_error_m']), _f(r['settle_5pct_s']), _f(r['settle_1cm_s']),
                     _f(r['final_error_m'], '.2e'), _f(r['rms_error_m'], '.3e'), _f(r['peak_v'], '.2f'),
                     _f(r['peak_w'], '.2f'), after])
    return headers, rows


def _observer_table(run: RunData):
    headers = ['follower', 'observer', 'quantity', f'max after {OBSERVER_SKIP_S:g} s',
               f'rms after {OBSERVER_SKIP_S:g} s',
               'max (whole run)']
    rows = []
    for f in run.parents:
        e = run.observer_errors.get(f)
        if e is None:
            rows.append([f, '— (state feedback)' if run.feedback == 'state' else 'not recorded', '', '', '', ''])
            continue
        if e['type'] == 'parent_velocity':
            for q, unit in (('v', 'm/s'), ('w', 'rad/s')):
                s = e[q]
                rows.append([f, 'parent_velocity', f'|{q}^ - {q}_parent| [{unit}]', _f(s['max_after_1s'], '.3e'),
                             _f(s['rms_after_1s'], '.3e'), _f(s['max'], '.3e')])
        else:
            s = e['sigma']
            rows.append([f, 'extended', '|sigma^ - F(v_i, w_i, e_theta)| [m/s] (includes eta)',
                         _f(s['max_after_1s'], '.3e'), _f(s['rms_after_1s'], '.3e'), _f(s['max'], '.3e')])
    return headers, rows


def _topic_table(run: RunData):
    headers = ['topic', 'type', 'messages', 'rate [Hz]', 'latency median [ms]', 'p95 [ms]', 'max [ms]']
    rows = []
    for topic, r in run.rates.items():
        lat = run.latencies.get(topic)
        rows.append([topic, r['type'], str(r['count']), _f(r['rate_hz'], '.2f', '—'),
                     _f(lat['median_ms'], '.3f') if lat else '—', _f(lat['p95_ms'], '.3f') if lat else '—',
                     _f(lat['max_ms'], '.3f') if lat else '—'])
    return headers, rows


def _diagnostics_table(run: RunData):
    by_name: Dict[str, dict] = {}
    for d in run.diagnostics:
        e = by_name.setdefault(d['name'], {'hw': d['hardware_id'], 'n': 0, 'worst': 0, 'last': d})
        e['n'] += 1
        e['worst'] = max(e['worst'], d['level'])
        e['last'] = d
    headers = ['status', 'hardware_id', 'messages', 'worst level', 'last level', 'last message', 'last values']
    rows = [[name, e['hw'], str(e['n']), _level_name(e['worst']), _level_name(e['last']['level']),
             e['last']['message'], ', '.join(f'{k}={v}' for k, v in e['last']['values'].items())]
            for name, e in sorted(by_name.items())]
    return headers, rows


def clock_mode(run: RunData) -> str:
    """How the run kept time: 'lockstep (simulation time on /clock)' or 'wall (wall-clock time)', from
    /formation/scenario (`clock`, the orchestrator's), else the scenario's simulation.clock."""
    mode = run.info.get('clock') or (run.scenario.simulation.clock if run.scenario is not None else 'wall')
    return 'lockstep (simulation time on /clock)' if mode == 'lockstep' else 'wall (wall-clock time)'


def _run_blocks(run: RunData, summary: dict, title: str) -> list:
    blocks = [('h2', title),
              ('p', f'{run.path}: {run.task}, {run.feedback} feedback'
                    + (f' ({run.observer_type} observer)' if run.observer_type else '')
                    + f', controller {run.controller}, {len(run.robots)} robots, '
                    f'{run.t.size} samples over {run.t[-1] - run.t[0]:.2f} s; t = 0 at {run.start_source}'
                    + (f"; run id {run.info['run_id']}" if run.info.get('run_id') else '')
                    + f"; clock {clock_mode(run)}" + '.'),
              ('table',) + _follower_table(run, summary)]
    if run.task == 'formation' and run.scenario is not None:
        infeasible = run.scenario.infeasible()
        blocks.append(('p', f'Feasibility under the limits: {infeasible.describe()}; errors after that instant '
                       'are the limits\', not the controller\'s.' if infeasible is not None else
                       f'Feasibility under the limits: the formation can be held for the whole run '
                       f'({run.scenario.duration:g} s; core.feasibility).'))
    if run.task == 'formation':
        blocks += [('h3', 'Observer estimation error'),
                   ('p', 'parent_velocity: estimates against the parent\'s recorded odom twist; extended: '
                         'sigma^ against F(v_i, w_i, e_theta) (core.formation.parent_term) from the recorded '
                         'poses and parent twist, so the difference includes the disturbance eta. rms over '
                         f't >= {OBSERVER_SKIP_S:g} s.'),
                   ('table',) + _observer_table(run)]
    if run.recording.get('truncated'):
        blocks.insert(2, ('p', describe_extent(run.recording) + '.'))
    if run.notes:
        blocks += [('h3', 'Notes'), ('ul', run.notes)]
    return blocks


STATUS_CLASS = {MET: 'MET', NOT_MET: 'NOT', NOT_JUDGED: 'NA', NOT_APPLICABLE: 'NA'}   # report.html's colour per status


def _data_uri(path: Path) -> str:
    """An image file as a data: URI, so report.html is self-contained."""
    mime = 'image/gif' if path.suffix == '.gif' else 'image/png'
    return f'data:{mime};base64,' + base64.b64encode(path.read_bytes()).decode('ascii')


@functools.lru_cache(maxsize=1)
def _templates():
    """The Jinja2 environment of the report templates (package data: nmr_formation/templates/*.j2); the HTML
    one autoescaped."""
    import jinja2
    env = jinja2.Environment(loader=jinja2.PackageLoader('nmr_formation', 'templates'),
                             autoescape=jinja2.select_autoescape(enabled_extensions=('html.j2',)),
                             trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
                             undefined=jinja2.StrictUndefined)
    env.filters['md_cell'] = lambda cell: str(cell).replace('|', '\\|')
    env.filters['data_uri'] = _data_uri
    env.globals['STATUS_CLASS'] = STATUS_CLASS
    return env


def render_report(blocks: list, title: str) -> Dict[str, str]:
    """{'md': report.md, 'html': report.html} of the report's blocks: ('h1' | 'h2' | 'h3', text), ('p', text),
    ('ul', items), ('claims', evaluate_claims' dicts), ('table', headers, rows), ('img', path, caption)."""
    env = _templates()
    return {kind: env.get_template(f'report.{kind}.j2').render(blocks=blocks, title=title)
            for kind in ('md', 'html')}


def default_out_dir(bag_path) -> Path:
    """Where `analyze` writes by default: the directory that holds the bag directory (the run's directory
    of `nmr-formation run`), or a bare .mcap file's directory.  Never inside a bag directory."""
    where = locate_bag(bag_path)
    return Path(os.path.dirname(os.path.abspath(where.directory or where.file)))


def analyze(bag_path, out_dir=None, compare: Sequence = (), loaded: tuple | None = None) -> dict:
    """Analyse a recording (and optional comparison recordings) into out_dir; returns what was written.

    Each recording is a bag directory or an .mcap file; out_dir defaults to `default_out_dir(bag_path)`.
    `loaded`: the (RunData, summary) of `bag_path` when the caller has them already (`load_run`,
    `summary_from_run`: the orchestrator's finalize), so the recording is read once."""
    bag_path = os.fspath(bag_path)
    run, summary = loaded if loaded is not None else (None, None)
    if run is None:
        run = load_run(bag_path)
        summary = summary_from_run(run)
    others = [load_run(os.fspath(p)) for p in compare]
    runs = [(run, summary)] + [(r, summary_from_run(r)) for r in others]
    out = Path(out_dir) if out_dir else default_out_dir(bag_path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / '.nmr_formation_write_test'
        probe.write_text('')
        probe.unlink()
    except OSError as err:
        raise AnalysisError(f'{out}: cannot write the analysis there ({err.strerror or err})') from None

    claims = evaluate_claims(runs, comparing=bool(others))
    summary['claims'] = claims
    figures: Dict[str, Path] = {}
    figures['paths'] = plot_paths(run, out / 'paths.png')
    key = 'followers' if 'followers' in summary else 'robots'
    for f in run.parents:
        figures[f'errors_{f}'] = plot_errors(run, f, summary[key][f], out / f'errors_{f}.png')
    figures['inputs'] = plot_inputs(run, out / 'inputs.png')
    sliding = plot_sliding(run, out / 'sliding.png')
    if sliding is not None:
        figures['sliding'] = sliding
    if others and run.task == 'formation':
        figures['compare'] = plot_compare([r for r, _ in runs], out / 'compare.png')

    summary_path = out / 'summary.json'
    summary_path.write_text(json.dumps(summary, indent=2) + '\n')
    csv_path = write_timeseries(run, out / 'timeseries.csv')

    title = f'nmr_formation run report: {run.name}'
    truncation = [f'{r.name}: {describe_extent(r.recording)}' for r, _ in runs if r.recording.get('truncated')]
    head, head_files = report_head(run, summary, claims, out)   # the animation and the one-screen summary
    blocks: list = [('h1', title)] + head
    if truncation:
        blocks += [('h2', 'Truncated recording'), ('ul', truncation),
                   ('p', 'Settle times, final and rms errors below are those of the data that exist; a claim whose '
                         f'verdict needs the missing data is {NOT_JUDGED}.')]
    blocks += [('h2', 'Paper claims'), ('claims', claims),
                    ('p', f"Settle times: t1cm is the time after which |e| <= {SETTLE_ABS * 100:g} cm for the rest "
                          f"of the run, t5% the same for {SETTLE_REL:.0%} of |e(0)| (core.metrics.settle_time), on "
                          "the offset-point error recomputed from the recorded ground-truth poses (odom).")]
    blocks += _run_blocks(run, summary, f'Run: {run.name}')
    for r, s in runs[1:]:
        blocks += _run_blocks(r, s, f'Compared run: {r.name}')
    blocks += [('h2', 'Figures')]
    captions = {'paths': 'X-Y paths with formation snapshots and digraph edges (Figs. 13/19)',
                'inputs': 'Applied inputs v, w per robot (Fig. 18)',
                'sliding': 'Sliding surfaces s_x, s_y (Fig. 20)',
                'compare': 'State vs output feedback errors (Fig. 28)'}
    for name, p in figures.items():
        cap = captions.get(name) or f'{name[7:]}: e_x, e_y, e_theta vs t (Figs. 14-17 / 22-25)'
        blocks.append(('img', p, cap))
    for i, (r, _) in enumerate(runs):
        blocks += [('h2', f'Messages: {r.name}'),
                   ('p', 'rate = (messages - 1) / (last - first log time) of the topic; '
                         'latency = log time - header stamp (stamped types only).'),
                   ('table',) + _topic_table(r)]
        if r.diagnostics:
            blocks += [('h3', f'Diagnostics: {r.name}'), ('table',) + _diagnostics_table(r)]
    md_path, html_path = out / 'report.md', out / 'report.html'
    text = render_report(blocks, title)
    md_path.write_text(text['md'])
    html_path.write_text(text['html'])
    return {'summary': summary, 'claims': claims, 'figures': {k: str(v) for k, v in figures.items()},
            'summary_json': str(summary_path), 'timeseries_csv': str(csv_path), 'report_md': str(md_path),
            'report_html': str(html_path), 'report_files': {k: str(v) for k, v in head_files.items()},
            'runs': [{'path': r.path, 'feedback': r.feedback, 'summary': s, 'notes': list(r.notes),
                      'recording': dict(r.recording), 'truncation': describe_extent(r.recording)}
                     for r, s in runs]}


def write_timeseries(run: RunData, path) -> Path:
    """The run's grid columns as CSV (the layout of `nmr-formation sim`'s timeseries.csv)."""
    path = Path(path)
    names = list(run.columns)
    table = np.column_stack([run.columns[c] for c in names])
    with open(path, 'w', newline='') as fh:
        fh.write(','.join(names) + '\n')
        np.savetxt(fh, table, delimiter=',', fmt='%.9g')
    return path


