"""`nmr-formation`: check, sim, sweep, run, analyze and replay scenarios, and plan their launch files.  See README.md."""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from .outdir import OutDirError, analysis_policy, check_path, claim, claim_fresh
from .limits import BoundError, one_line
from .live import DEFAULT_PORT, HOST, INSTALL_HINT
from .scenario import FEEDBACKS, OBSERVERS, ScenarioError, load_scenario

EXIT_BAD_INPUT = 2


def _load(args, command: str, out=None):
    """The scenario with the command line's overrides, after every check `command` relies on
    (nmr_formation.preflight): a bad file or a request beyond a bound exits 2 before anything starts."""
    from .preflight import preflight
    scn = load_scenario(args.scenario)
    scn = scn.with_overrides(feedback=getattr(args, 'feedback', None), duration=getattr(args, 'duration', None),
                             observer=getattr(args, 'observer', None), clock=getattr(args, 'clock', None))
    out = out(scn) if callable(out) else out
    if out is not None:
        check_path(out)                     # the directory itself first (outdir), then the files below it
    preflight(scn, command, compose=getattr(args, 'compose', None) or 'node', out=out)
    return scn


def warn_infeasible(scn) -> None:
    """A warning on stderr when the formation cannot be held under the limits for the whole run."""
    infeasible = scn.infeasible()
    if infeasible is not None:
        print(f'warning: {scn.path}: {infeasible.describe()} (duration {scn.duration:g} s; shorten the run, '
              'raise limits.v_max / w_max or slow the leader)', file=sys.stderr)


GRAPH_LINES = 24            # `check` lists every edge of a formation up to this many followers, else the ends


def graph_lines(scn, limit: int = GRAPH_LINES) -> list[str]:
    """The formation's digraph as `check` prints it: a summary line, then `parent -> child  L  psi` per
    follower (parents first; the first and last limit/2 of a bigger fleet, with what was left out)."""
    followers = scn.followers
    depth = {scn.leader.name: 0}
    for r in followers:                   # parents first: one pass
        depth[r.name] = depth[r.parent] + 1
    per_depth: dict[int, int] = {}
    for r in followers:
        per_depth[depth[r.name]] = per_depth.get(depth[r.name], 0) + 1
    kids: dict[str, int] = {}
    for r in followers:
        kids[r.parent] = kids.get(r.parent, 0) + 1
    if scn.fleet is not None:
        f = scn.fleet
        extra = ''.join(f', {k} {f[k]}' for k in ('angle', 'branching') if k in f)
        source = f"generated: fleet {f['shape']} of {f['count']}, spacing {f['spacing']:g} m{extra}"
    else:
        source = 'followers as listed'
    shown = sorted(per_depth.items())
    levels = ', '.join(f'{d}: {n}' for d, n in shown[:12]) + (', ...' if len(shown) > 12 else '')
    lines = [f'graph ({source}): {len(followers)} followers, {max(per_depth)} deep (robots per depth {levels}), '
             f'at most {max(kids.values())} children per robot']
    width = max(len(f'{r.parent} -> {r.name}') for r in followers)

    def edge(r) -> str:
        g = r.geometry
        return (f"  {f'{r.parent} -> {r.name}':<{width}}  L = {g.separation:.3f} m  "
                f'psi = {math.degrees(g.bearing) % 360.0:6.2f} deg  depth {depth[r.name]}')
    if len(followers) <= limit:
        lines += [edge(r) for r in followers]
    else:
        half = limit // 2
        lines += [edge(r) for r in followers[:half]]
        lines.append(f'  ... {len(followers) - 2 * half} more')
        lines += [edge(r) for r in followers[-half:]]
    return lines


def cmd_check(args) -> int:
    scn = _load(args, 'check')
    if scn.task == 'formation':
        print(f'{args.scenario}: ok ({scn.task}, {len(scn.robots)} robots, leader {scn.leader.name})')
        print('\n'.join(graph_lines(scn)))
    else:
        print(f'{args.scenario}: ok ({scn.task}, 1 robot: {scn.leader.name})')
    if scn.hosts:
        from .scenario.digest import scenario_digest
        digest = scenario_digest(scn, args.compose or 'node')['sha256']
        print(f'scenario digest {digest[:12]} with these options (`run --host` compares it across the hosts)')
    warn_infeasible(scn)
    return 0


def out_claim(args, default, kind: str, source):
    """The output directory of a command (nmr_formation.outdir): `--out` must be new or empty; the default
    name, when taken, becomes the first free numbered one, and a note says so."""
    if args.out is not None:
        return claim(args.out, kind, source)
    got = claim_fresh(default, kind, source)
    if str(got.path) != str(default):
        print(f'note: {default} holds an earlier result; writing to {got.path}', file=sys.stderr)
    return got


def cmd_sim(args) -> int:
    from .allocator import keep_freed_memory
    from .sim import Diverged, format_table, simulate, write_outputs
    keep_freed_memory()
    scn = _load(args, 'sim')
    warn_infeasible(scn)
    with out_claim(args, f'out/sim_{scn.feedback}', 'sim', scn.path) as out:
        try:
            result = simulate(scn)
        except Diverged as exc:
            from .preflight import diverged
            raise diverged(scn, exc, '(no results written)') from None
        summary_path, csv_path = write_outputs(result, out.path, claimed=True)
    print(f'{scn.task}, {scn.feedback} feedback, {scn.duration:g} s, controller {scn.controller.type}')
    print(format_table(result.summary))
    print(f'wrote {summary_path} and {csv_path}')
    return 0


def sweep_spec(args, scn):
    """The scenario's sweep: section with the command line's overrides, validated by scenario.parse_sweep
    (errors name the option that was given)."""
    from .scenario import parse_sweep
    given = {}
    for key, option, value in (('samples', '--samples', args.samples), ('seed', '--seed', args.seed),
                               ('grid', '--grid', args.grid), ('steps', '--steps', args.steps),
                               ('worst', '--worst', args.worst)):
        if value is not None:
            given[key] = (option, value)
    raw = dict(scn.raw.get('sweep') or {}) if isinstance(scn.raw.get('sweep'), dict) else scn.raw.get('sweep')
    if not given and not args.perturb and raw is None:
        raise ScenarioError('sweep', 'missing; add a sweep: section to the scenario, e.g. sweep: {samples: 100, '
                            'seed: 1, perturb: {heading_spread: 30, k: [4, 12]}} (README, Sweeps)', scn.path)
    raw = dict(raw or {})
    if args.perturb:
        perturb = dict(raw.get('perturb') or {}) if isinstance(raw.get('perturb'), dict) else {}
        for item in args.perturb:
            name, eq, text = item.partition('=')
            try:
                value = [float(x) for x in text.split(':')] if eq else []
            except ValueError:
                value = []
            if len(value) not in (1, 2):
                raise ScenarioError('--perturb', f'{one_line(item)[:60]!r}: write NAME=VALUE or NAME=LO:HI, e.g. '
                                    'k=4:12 or heading_spread=30', scn.path)
            perturb[name] = value[0] if len(value) == 1 else value
            given[f'perturb.{name}'] = (f'--perturb {name}', value)
        raw['perturb'] = perturb
    if 'grid' in given:
        raw.pop('samples', None)          # --grid turns a Monte-Carlo section into a grid ...
    if 'samples' in given:
        raw.pop('grid', None)             # ... and --samples a grid into a Monte-Carlo
        raw.pop('steps', None)
    for key, (_, value) in given.items():
        if not key.startswith('perturb.'):
            raw[key] = list(value) if isinstance(value, list) else value
    try:
        return parse_sweep(raw, scn.task, scn.disturbance)
    except ScenarioError as exc:
        option = next((opt for key, (opt, _) in given.items() if exc.field.startswith(f'sweep.{key}')), None)
        raise ScenarioError(option or exc.field, exc.message, scn.path) from None


def cmd_sweep(args) -> int:
    import time
    from . import sweep as sw
    scn = _load(args, 'sim')
    spec = sweep_spec(args, scn)
    if args.workers < 1:
        raise ScenarioError('--workers', f'must be >= 1, got {args.workers}')
    if args.chunk is not None and args.chunk < 1:
        raise ScenarioError('--chunk', f'must be >= 1, got {args.chunk}')
    cases = sw.make_cases(scn, spec)
    sw.check_cases(scn, spec, cases)             # every case valid and the whole sweep bounded, up front
    mode = (f'grid {spec.grid[0]} x {spec.grid[1]} ({spec.steps[0]} x {spec.steps[1]})' if spec.grid
            else f'Monte-Carlo, seed {spec.seed}')
    where = 'this process' if args.scheduler is None else (
        f'a local Dask cluster of {args.workers} workers' if args.scheduler == 'local' else args.scheduler)
    with out_claim(args, f'out/sweep_{Path(scn.path).stem}', 'sweep', scn.path) as out:
        print(f'sweep of {scn.path}: {len(cases)} cases ({mode}), {len(scn.followers)} followers, '
              f'{scn.duration:g} s each, on {where}', flush=True)
        start = time.monotonic()
        try:
            rows = sw.run_cases(scn.path, cases, scheduler=args.scheduler, workers=args.workers,
                                chunk=args.chunk)
        except sw.SchedulerError as exc:
            out.abandon()
            print(f'error: {one_line(str(exc))}', file=sys.stderr)
            return EXIT_BAD_INPUT
        wall = time.monotonic() - start
        summary = sw.summarize(scn, spec, rows)
        summary['wall_s'] = round(wall, 3)
        summary['scheduler'] = args.scheduler or 'in-process'
        written = sw.write_results(out.path, scn, spec, cases, rows, summary)
    print(sw.format_table(summary, spec))
    print(f'{len(cases)} cases in {wall:.1f} s; wrote {", ".join(p.name for p in written)} in {out.path}')
    return 0


def cmd_run(args) -> int:
    def default_out(scn):
        return args.out or f'out/{Path(scn.path).stem}_{scn.feedback}'
    scn = _load(args, 'run', out=default_out)   # a bad scenario exits 2 before anything starts
    warn_infeasible(scn)
    from .orchestrator import READY_TIMEOUT, SAFE_DOMAIN_IDS, SAFE_DOMAIN_TEXT, run
    if args.domain_id is not None and args.domain_id not in SAFE_DOMAIN_IDS:
        raise ScenarioError('--domain-id', f'must be in {SAFE_DOMAIN_TEXT} (0 is the shared default, 102..214 '
                            f'collide with ephemeral ports), got {args.domain_id}')

    transport = _transport(args, scn)
    if args.foxglove is not None and not _foxglove_ok(args.foxglove):
        return EXIT_BAD_INPUT
    out = out_claim(args, f'out/{Path(scn.path).stem}_{scn.feedback}', 'run', scn.path)
    return run(scn, out.path, domain_id=args.domain_id, respawn=args.respawn, progress=not args.no_progress,
               compose=args.compose, claim=out, host=args.host, transport=transport,
               start_discovery_server=args.start_discovery_server,
               ready_timeout=READY_TIMEOUT if args.ready_timeout is None else args.ready_timeout,
               foxglove=args.foxglove)


def _transport(args, scn):
    """`run --host / --discovery-server / --start-discovery-server` checked against the scenario (exit 2)."""
    from .network import NetworkError, Transport, parse_server
    if args.host is not None:
        if not scn.hosts:
            raise ScenarioError('--host', f'{scn.path} has no hosts: section; add one mapping hosts to robots '
                                '(docs/deployment.md)')
        if args.host not in scn.hosts:
            raise ScenarioError('--host', f'unknown host {args.host!r} (hosts: {", ".join(scn.hosts)})')
        if scn.simulation.clock == 'lockstep' and args.respawn:
            raise ScenarioError('--respawn', 'a lockstep run resumes a node on one host only; leave out '
                                '--respawn across hosts, or run on one host')
    if args.start_discovery_server and not args.discovery_server:
        raise ScenarioError('--start-discovery-server', 'needs --discovery-server IP:PORT (where it listens)')
    if args.ready_timeout is not None and not args.ready_timeout > 0:
        raise ScenarioError('--ready-timeout', f'must be > 0 s, got {args.ready_timeout:g}')
    server = None
    if args.discovery_server:
        try:
            ip, port = parse_server(args.discovery_server)
        except NetworkError as exc:
            raise ScenarioError('--discovery-server', str(exc).split(': ', 1)[1]) from None
        server = f'{ip}:{port}'
    return Transport(lan=args.host is not None or server is not None, discovery_server=server)


def _foxglove_ok(port: int) -> bool:
    """--foxglove PORT can be served (the SDK is installed, the port is free); else one line on stderr."""
    from .live import LiveError, check_port, require_sdk
    try:
        require_sdk()
        check_port(port)
    except LiveError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return False
    return True


def cmd_plan(args) -> int:
    from .launch_file import LaunchFileError, launch_params_dir, write_launch
    scn = _load(args, 'plan')
    launch = Path(args.launch)
    try:                       # checked before anything is written: where the file and its parameters go
        check_path(launch.parent, '--launch')
        check_path(launch_params_dir(launch), '--launch')
        if launch.is_dir():
            raise OutDirError(f'--launch {launch}: is a directory; name the launch file, e.g. '
                              f'{launch / (Path(scn.path).stem + "_" + scn.feedback + ".launch.xml")}')
    except OutDirError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        written = write_launch(scn, args.launch, share=args.share)
    except LaunchFileError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f'error: --launch {args.launch}: cannot write {exc.filename or "it"}: {exc.strerror or exc}',
              file=sys.stderr)
        return EXIT_BAD_INPUT
    # the parameter files of an earlier plan of this launch file that this one did not write (fewer robots)
    params = launch_params_dir(args.launch)
    stale = sorted(set(params.glob('*.yaml')) - {Path(w) for w in written})
    for old in stale:
        old.unlink()
    print(f'wrote {written[0]} and {len(written) - 1} parameter files in {params}'
          + (f' (removed {len(stale)} of an earlier plan)' if stale else ''))
    return 0


def cmd_analyze(args) -> int:
    from .analysis import AnalysisError, analyze, default_out_dir
    from .bag import BagError, locate_bag
    from .sim import format_table
    try:
        where = locate_bag(args.bag)
    except BagError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    bag = where.directory or where.file
    default = default_out_dir(args.bag)
    # an analysis is derived data: it may replace the analysis of the same recording (outdir.analysis_policy)
    with claim(default if args.out is None else args.out, 'analysis', os.path.abspath(bag),
               may_replace=analysis_policy(bag, default if args.out is None else None)) as out:
        try:
            result = analyze(args.bag, str(out.path), compare=args.compare)
        except AnalysisError as exc:
            out.abandon()
            print(f'error: {exc}', file=sys.stderr)
            return EXIT_BAD_INPUT
        written = [result['summary_json'], result['timeseries_csv'], result['report_md'], result['report_html'],
                   *result['figures'].values(), *result['report_files'].values()]
        removed = out.remove_stale(written)
        out.update(compare=[os.path.abspath(c) for c in args.compare], files=sorted(Path(w).name for w in written))
    for run in result['runs']:
        if run['truncation']:
            print(f"{run['truncation']} ({run['path']})")
    print(format_table(result['summary']))
    for run in result['runs']:
        for note in run['notes']:
            print(f"note: {run['path']}: {note}")
    for judged in result['claims']:
        print(f"{judged['claim']}: {judged['status']} ({judged['detail'].split(';')[0]})")
    print(f"wrote {result['report_md']}, {result['report_html']}, {result['summary_json']} and "
          f"{len(result['figures'])} figures" + (f" (replacing this recording's earlier analysis; removed "
                                                  f"{', '.join(removed)})" if removed else ''))
    return 0


def cmd_replay(args) -> int:
    if args.foxglove is not None and not _foxglove_ok(args.foxglove):
        return EXIT_BAD_INPUT
    try:
        from .analysis import AnalysisError
        from .replay import replay
        return replay(args.bag, rate=args.rate, topics=args.topics or None, clock_hz=args.clock, loop=args.loop,
                      start_offset=args.start_offset, markers=args.markers, domain_id=args.domain_id,
                      delay=args.delay, verbose=True, foxglove=args.foxglove)
    except AnalysisError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 0


def build_parser() -> argparse.ArgumentParser:
    from .launch_plan import COMPOSE_HELP
    p = argparse.ArgumentParser(prog='nmr-formation', description=__doc__)
    sub = p.add_subparsers(dest='command', required=True)
    c = sub.add_parser('check', help='validate a scenario file and exit')
    c.add_argument('scenario')
    c.add_argument('--duration', type=float, help='check for this run length [s] (as run --duration)')
    c.add_argument('--feedback', choices=FEEDBACKS, help='check for this feedback (as sim/run --feedback)')
    c.add_argument('--observer', choices=OBSERVERS, help='check for this observer (as sim/run --observer)')
    c.add_argument('--clock', choices=['wall', 'lockstep'], help='check for this clock (as run --clock)')
    c.add_argument('--compose', default='node', metavar='node|robot|fleet|fleet:K',
                   help='check the process count for this layout (as run --compose)')
    c.set_defaults(func=cmd_check)
    s = sub.add_parser('sim', help='headless lockstep simulation (the reference)')
    s.add_argument('scenario')
    s.add_argument('--feedback', choices=FEEDBACKS)
    s.add_argument('--observer', choices=OBSERVERS, help="observer type in output feedback (default: the file's)")
    s.add_argument('--duration', type=float)
    s.add_argument('--out', help='output directory, new or empty (default out/sim_<feedback>, or the first free '
                                 'out/sim_<feedback>-N)')
    s.set_defaults(func=cmd_sim)
    r = sub.add_parser('run', help='run the scenario as ROS 2 nodes (one process each) and record it')
    r.add_argument('scenario')
    r.add_argument('--feedback', choices=FEEDBACKS)
    r.add_argument('--observer', choices=OBSERVERS, help="observer type in output feedback (default: the file's)")
    r.add_argument('--duration', type=float, help='scenario time to run [s]')
    r.add_argument('--out', help='output directory, new or empty (default out/<scenario-stem>_<feedback>, or the '
                                 'first free ...-N)')
    r.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID for the run (default: a free one in 1..101 or 215..232)')
    r.add_argument('--respawn', action='store_true', help='restart a node that dies (up to 3 times)')
    r.add_argument('--compose', default='node', metavar='node|robot|fleet|fleet:K', help=COMPOSE_HELP)
    r.add_argument('--clock', choices=['wall', 'lockstep'],
                   help='wall-clock time, or lockstep simulation time on /clock (default: simulation.clock)')
    r.add_argument('--no-progress', action='store_true', help='no progress line')
    r.add_argument('--host', metavar='NAME', help="across hosts: start only this host's nodes (the scenario's "
                   "hosts: section); the recorder's host publishes the start and records (docs/deployment.md)")
    r.add_argument('--discovery-server', metavar='IP[:PORT]',
                   help='discover through this Fast DDS discovery server (ROS_DISCOVERY_SERVER) instead of '
                        'multicast; port default 11811')
    r.add_argument('--start-discovery-server', action='store_true',
                   help='also run that discovery server here, listening on IP:PORT, for the length of the run')
    r.add_argument('--ready-timeout', type=float, metavar='S',
                   help='seconds to wait for every node (every host) to be up and matched (default 90)')
    r.add_argument('--foxglove', type=int, nargs='?', const=DEFAULT_PORT, metavar='PORT',
                   help=f'serve the run live to Foxglove on ws://{HOST}:PORT (default {DEFAULT_PORT}; '
                        f'needs {INSTALL_HINT})')
    r.set_defaults(func=cmd_run)
    w = sub.add_parser('sweep', help="Monte-Carlo or grid study on the headless reference (the scenario's sweep: "
                                     'section)')
    w.add_argument('scenario')
    w.add_argument('--samples', type=int, help='Monte-Carlo cases (sweep.samples)')
    w.add_argument('--seed', type=int, help='seed of the draws (sweep.seed)')
    w.add_argument('--perturb', action='append', metavar='NAME=V|LO:HI',
                   help='a perturbation (sweep.perturb.NAME): a fixed value or a range; repeatable')
    w.add_argument('--grid', nargs=2, metavar='NAME', help='grid mode over two perturbations of sweep.perturb')
    w.add_argument('--steps', type=int, help='values per grid axis (sweep.steps)')
    w.add_argument('--worst', type=int, help='worst cases written back as scenario files (sweep.worst)')
    w.add_argument('--feedback', choices=FEEDBACKS)
    w.add_argument('--observer', choices=OBSERVERS, help="observer type in output feedback (default: the file's)")
    w.add_argument('--duration', type=float, help='run length of every case [s]')
    w.add_argument('--scheduler', metavar='local|ADDRESS',
                   help='run the chunks on Dask: a local cluster (local) or the scheduler at ADDRESS '
                        '(tcp://host:8786); default: in this process')
    w.add_argument('--workers', type=int, default=2, help='worker processes of --scheduler local (default 2)')
    w.add_argument('--chunk', type=int, help='cases per chunk (one vectorised batch each; default: all in '
                                             'process, on Dask an equal share per worker within one vectorised run each); '
                                             'results do not depend on it')
    w.add_argument('--out', help='output directory, new or empty (default out/sweep_<scenario-stem>, or the '
                                 'first free ...-N)')
    w.set_defaults(func=cmd_sweep)
    pl = sub.add_parser('plan', help='write a ROS 2 launch file (XML) starting the nodes of `run`, for ros2 launch')
    pl.add_argument('scenario')
    pl.add_argument('--feedback', choices=['state', 'output'])
    pl.add_argument('--launch', required=True, metavar='FILE',
                    help='the launch file to write, e.g. launch/v_formation_state.launch.xml; its parameter files '
                         'go to <its dir>/params/<stem>/ (stem: the name without .launch.xml)')
    pl.add_argument('--share', action='store_true',
                    help='name the parameter files $(find-pkg-share nmr_formation)/launch/params/<stem>/... (for a '
                         "launch file installed in the package's share/launch) instead of $(dirname)/params/<stem>/...")
    pl.set_defaults(func=cmd_plan)
    a = sub.add_parser('analyze', help='figures, summary.json and a report from a recording (a rosbag2 bag)')
    a.add_argument('bag', help='recording of a run: its bag directory (OUT/<scenario>) or its .mcap file')
    a.add_argument('--out', help='output directory (default: the directory holding the bag directory, i.e. '
                                 "the run's OUT; for a bare .mcap file, the file's directory); new or empty, or "
                                 'holding an earlier analysis of the same recording, which is replaced')
    a.add_argument('--compare', nargs='+', action='extend', default=[], metavar='OTHER',
                   help='other recordings (bag directories or .mcap files) to compare with (e.g. output vs '
                        'state feedback)')
    a.set_defaults(func=cmd_analyze)
    y = sub.add_parser('replay', help='publish a recording again, like ros2 bag play')
    y.add_argument('bag', help='recording: a rosbag2 bag directory (MCAP storage) or its .mcap file')
    y.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    y.add_argument('--topics', nargs='+', action='extend', metavar='T', help='replay only these topics')
    y.add_argument('--clock', type=float, nargs='?', const=100.0, metavar='HZ',
                   help='publish /clock with the recorded time (default 100 Hz)')
    y.add_argument('--loop', action='store_true', help='play again from the start when done')
    y.add_argument('--start-offset', type=float, default=0.0, metavar='S', help='skip the first S seconds')
    y.add_argument('--markers', action='store_true',
                   help='also publish /formation/markers (visualization_msgs/MarkerArray) for RViz/Foxglove')
    y.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID to publish on (default: the environment)')
    y.add_argument('--delay', type=float, default=0.5, metavar='S',
                   help='wait S seconds for discovery before the first message (default 0.5)')
    y.add_argument('--foxglove', type=int, nargs='?', const=DEFAULT_PORT, metavar='PORT',
                   help=f'also serve the replay to Foxglove on ws://{HOST}:PORT (default {DEFAULT_PORT}; '
                        f'needs {INSTALL_HINT})')
    y.set_defaults(func=cmd_replay)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f'error: {exc.line()}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except OutDirError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except BoundError as exc:
        print(f'error: {one_line(str(exc))}', file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == '__main__':
    sys.exit(main())
