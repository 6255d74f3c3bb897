"""summary.json of a recorded run and the paper's claims judged on it.

`summary_from_run` gives summary.json as `nmr-formation sim` writes it (`core.metrics.build_summary` on the
recorded poses) plus `recording` (`extent.recording_extent`).  `evaluate_claims` judges the paper's three
claims on the analysed runs: the state- and output-feedback convergence limits on the worst follower's
settle time t1cm, and that output feedback recovers state feedback.  A claim a truncated recording cannot
decide is NOT JUDGED; one no given bag applies to is N/A.
"""
from __future__ import annotations

import math
from typing import List

from ..core.metrics import SETTLE_ABS, build_summary
from .reconstruction import RunData, load_run

CLAIM_SF = 'SF errors converge < 2 s'
CLAIM_OF = 'OF errors converge < 1.2 s'
CLAIM_RECOVERS = 'OF recovers SF'
SF_LIMIT_S = 2.0
OF_LIMIT_S = 1.2
RECOVER_REL = 0.20          # OF settle_1cm within 20 % of SF ...
RECOVER_ABS_S = 0.20        # ... or within 0.2 s, whichever is larger
MET, NOT_MET = 'MET', 'NOT MET'   # a claim's status: the data show it holds, or that it does not
NOT_JUDGED = 'NOT JUDGED'   # a claim the recording holds too little data for
NOT_APPLICABLE = 'N/A'      # a claim no bag given applies to

# -------------------------------------------------------------------------------------------- summary

def summary_from_run(run: RunData) -> dict:
    """summary.json of `nmr-formation sim`, from the recorded poses."""
    summary = build_summary(run.feedback, run.parents, run.t, run.columns, task=run.task)
    summary['scenario'] = run.info.get('scenario_path') or run.path
    summary['recording'] = dict(run.recording)
    if run.refused:                                     # recorded odometry left out as jumps (_refuse_jumps)
        summary['refused_samples'] = dict(run.refused)
    if run.task == 'formation':
        summary['controller'] = run.controller
        summary['feasibility'] = run.scenario.feasibility() if run.scenario is not None else None
        if run.feedback == 'output':
            eps = run.scenario.observer.epsilon if run.scenario is not None else None
            summary['observer'] = {'type': run.observer_type, 'epsilon': eps}
    return summary


def summary_from_bag(bag_path) -> dict:
    return summary_from_run(load_run(bag_path))


# ---------------------------------------------------------------------------------------------- claims

def worst_settle(summary: dict):
    values = [r['settle_1cm_s'] for r in summary.get('followers', {}).values()]
    if not values:
        return None, None
    if any(v is None for v in values):
        worst = next(n for n, r in summary['followers'].items() if r['settle_1cm_s'] is None)
        return math.inf, worst
    worst = max(summary['followers'], key=lambda n: summary['followers'][n]['settle_1cm_s'])
    return summary['followers'][worst]['settle_1cm_s'], worst


def fmt_settle(x) -> str:
    if x is None:
        return 'n/a'
    return 'never' if x == math.inf else f'{x:.3f} s'


def _convergence_claim(claim: str, feedback: str, limit: float, runs) -> List[dict]:
    out = []
    for run, summary in runs:
        if run.task != 'formation' or run.feedback != feedback:
            continue
        value, worst = worst_settle(summary)
        met = value is not None and value < limit
        criterion = f'criterion: |e| <= 1 cm for the rest of the run, limit {limit:g} s'
        rec = run.recording
        if rec.get('truncated') and value is not None:
            # On data that end early a settle time is a lower bound of the whole run's: more data can only
            # show a later excursion above 1 cm.  So the data can prove NOT MET, never MET.
            until = rec['data_until_s']
            proven = value >= limit and (value != math.inf or until >= limit)
            if not proven:
                held = ('not settled by the end of the data' if value == math.inf
                        else f'max t1cm over followers = {fmt_settle(value)} ({worst}) on the data')
                out.append({'claim': claim, 'status': NOT_JUDGED, 'measured': value, 'run': run.name,
                            'detail': f'{run.name} holds data up to t = {until:.3f} s only ('
                                      + (f"{rec['missing_s']:.3f} s of the {rec['expected_duration_s']:g} s run "
                                         'missing' if rec.get('expected_duration_s') is not None
                                         else 'duration unknown')
                                      + f'): {held}, but whether |e| stays <= 1 cm for the rest of the run '
                                      f'needs the missing data; {criterion}'})
                continue
            shown = (f'{worst} is still above 1 cm at t = {until:.3f} s, where the data of {run.name} end '
                     '(truncated), after the limit' if value == math.inf else
                     f'max t1cm over followers >= {fmt_settle(value)} ({worst}) in {run.name}, shown by its data up '
                     f'to t = {until:.3f} s (truncated)')
            out.append({'claim': claim, 'status': NOT_MET, 'measured': value, 'run': run.name,
                        'detail': f'{shown}; {criterion}'})
            continue
        out.append({'claim': claim, 'status': MET if met else NOT_MET, 'measured': value, 'run': run.name,
                    'detail': f'max t1cm over followers = {fmt_settle(value)} ({worst}) in {run.name}; {criterion}'})
    if not out:
        kind = 'state' if feedback == 'state' else 'output'
        out.append({'claim': claim, 'status': NOT_APPLICABLE, 'measured': None, 'run': None,
                    'detail': f'no {kind}-feedback formation bag given (add one with --compare)'})
    return out


def _recovers_claim(runs, comparing: bool) -> dict:
    base = {'claim': CLAIM_RECOVERS, 'measured': None, 'run': None}
    rule = (f"rule: every follower's OF t1cm within max({RECOVER_REL:.0%} of SF, {RECOVER_ABS_S:g} s) of its SF "
            "t1cm, and both final errors < 1 cm")
    if not comparing:
        return dict(base, status=NOT_APPLICABLE, detail='needs a state- and an output-feedback bag (analyze SF_BAG '
                                                '--compare OF_BAG); ' + rule)
    formation = [(r, s) for r, s in runs if r.task == 'formation']
    main = formation[0] if formation else None
    sf = next(((r, s) for r, s in formation if r.feedback == 'state'), None)
    of = next(((r, s) for r, s in formation if r.feedback == 'output'), None)
    if main is not None and main[0].feedback == 'output':
        of = main
    elif main is not None:
        sf = main
    if sf is None or of is None:
        return dict(base, status=NOT_APPLICABLE, detail='the bags compared are not one state- and one output-feedback '
                                                'formation run; ' + rule)
    cut = [r for r, _ in (sf, of) if r.recording.get('truncated')]
    if cut:
        held = ', '.join(f"{r.name} up to t = {r.recording['data_until_s']:.3f} s" for r in cut)
        return dict(base, status=NOT_JUDGED, run=f'{sf[0].name} vs {of[0].name}',
                    detail=f'truncated recording ({held}): final errors and settle times of the whole runs '
                           'need the missing data; ' + rule)
    worst, worst_name, failures, finals = 0.0, None, [], 0.0
    common = [f for f in sf[1]['followers'] if f in of[1]['followers']]
    if not common:
        return dict(base, status=NOT_APPLICABLE, detail='the two runs have no follower in common; ' + rule)
    for f in common:
        a, b = sf[1]['followers'][f], of[1]['followers'][f]
        finals = max(finals, a['final_error_m'], b['final_error_m'])
        if a['final_error_m'] >= SETTLE_ABS or b['final_error_m'] >= SETTLE_ABS:
            failures.append(f'{f}: final error {a["final_error_m"]:.2e}/{b["final_error_m"]:.2e} m')
        ta, tb = a['settle_1cm_s'], b['settle_1cm_s']
        if ta is None or tb is None:
            failures.append(f'{f}: t1cm SF {fmt_settle(ta)}, OF {fmt_settle(tb)}')
            worst, worst_name = math.inf, f
            continue
        diff = abs(tb - ta)
        if diff > max(RECOVER_REL * ta, RECOVER_ABS_S):
            failures.append(f'{f}: t1cm SF {ta:.3f} s, OF {tb:.3f} s')
        if diff > worst:
            worst, worst_name = diff, f
    detail = (f'{sf[0].name} (SF) vs {of[0].name} (OF): max |t1cm OF - t1cm SF| = {fmt_settle(worst)}'
              f'{f" ({worst_name})" if worst_name else ""}, max final error {finals:.2e} m; ' + rule)
    if failures:
        detail += '; fails: ' + '; '.join(failures)
    return dict(base, status=NOT_MET if failures else MET, measured=worst, run=f'{sf[0].name} vs {of[0].name}',
                detail=detail)


def evaluate_claims(runs, comparing: bool) -> List[dict]:
    """runs: [(RunData, summary)], the analysed bag first."""
    return (_convergence_claim(CLAIM_SF, 'state', SF_LIMIT_S, runs)
            + _convergence_claim(CLAIM_OF, 'output', OF_LIMIT_S, runs)
            + [_recovers_claim(runs, comparing)])


