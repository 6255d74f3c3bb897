"""Post-run analysis of a recording: time series, summary.json, the paper's claims, figures and a report.

The layers, each a module (a later one imports only earlier ones):

* `records`: one pass over the bag (`nmr_formation.bag`) into per-topic records; `AnalysisError`;
* `extent`: how much of the run the bag holds (summary.json's `recording`; a truncated recording is a
  result, not an error);
* `reconstruction`: `load_run(bag)` -> RunData, the run on a common time grid with the errors recomputed
  from the recorded poses;
* `claims`: `summary_from_run` (summary.json as `nmr-formation sim` writes it) and `evaluate_claims`;
* `figures`: the paper's figures (matplotlib, Agg); `animation`: the GIF and the one-screen summary;
* `report`: `analyze(bag, out, compare)`, which writes everything, the report from the Jinja2 templates
  of nmr_formation/templates.

Anything unreadable, or a bag with nothing after the start, raises `AnalysisError` with a one-line message.
This module re-exports the names the rest of the package and the tests use.
"""
from .claims import (CLAIM_OF, CLAIM_RECOVERS, CLAIM_SF, NOT_JUDGED, OF_LIMIT_S, SF_LIMIT_S, evaluate_claims,
                     summary_from_bag, summary_from_run)
from .extent import bag_extent, common_end, describe_extent, describe_gaps, recording_extent
from .reconstruction import RunData, Series, load_run, watchdog_stops
from .records import (T_DIAG, T_HEADER, T_ODOM, T_POSE2D, T_STRING, T_TWIST, T_TWIST_ST, T_VEC, AnalysisError)
from .report import analyze, clock_mode, default_out_dir, render_report, write_timeseries

__all__ = ['AnalysisError', 'RunData', 'Series', 'analyze', 'bag_extent', 'clock_mode', 'common_end',
           'default_out_dir', 'describe_extent', 'describe_gaps', 'evaluate_claims', 'load_run', 'recording_extent',
           'render_report', 'summary_from_bag', 'summary_from_run', 'watchdog_stops', 'write_timeseries',
           'CLAIM_SF', 'CLAIM_OF',
           'CLAIM_RECOVERS', 'NOT_JUDGED', 'OF_LIMIT_S', 'SF_LIMIT_S', 'T_DIAG', 'T_HEADER', 'T_ODOM', 'T_POSE2D',
           'T_STRING', 'T_TWIST', 'T_TWIST_ST', 'T_VEC']
