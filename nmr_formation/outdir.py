"""Output directories: the one policy every command that writes results follows (`run`, `sim`, `analyze`,
`make demo`).  No ROS, no numpy.

The rule, as `ros2 bag record -o DIR` has it (it refuses an existing output folder):

* An output directory named with `--out` must be new or empty.  Anything else -- a directory holding an
  earlier run, a simulation, an analysis, or files of any kind -- is refused before anything starts:
  exit 2, one line naming what is there and a free alternative (`--out DIR-2`).  Nothing is overwritten,
  nothing is mixed, and a run with recording disabled never lands beside an older bag.
* Without `--out` a command writes to its default name (`out/<scenario>_<feedback>`, `out/sim_<feedback>`),
  or, when that holds an earlier result, to the first free numbered sibling (`-2`, `-3`, ...), and says
  where, as `ros2 bag record` names each default bag afresh.
* `analyze` writes derived data.  It may replace the analysis files (summary.json, timeseries.csv,
  report.md/.html, *.png) of the same recording -- in the run's own directory (whose run.json names that
  bag) or in a directory an earlier `analyze` of that bag wrote -- and then removes the figures of the
  earlier analysis that the new one did not write, so the directory shows one analysis.  It never writes
  into a directory holding another run's, simulation's or analysis's results.
* A claimed directory is locked: `MANIFEST` (`.nmr_formation.json`) is created in it and held with an
  exclusive `flock` for as long as the command runs, after the directory was made (`os.mkdir`, atomic) or
  found empty.  A second command on the same directory gets the lock refused at once and says which
  process holds it.  The kernel drops the lock when its process dies, however it dies; the manifest stays
  and says what wrote the directory (`kind`, `source`, `command`, `pid`, `started`) and how it ended
  (`state`: `done`, `failed`, or still `running` when the process died: a stale lock, reported as such).
* A path that cannot be a directory is refused up front with one line and exit 2: an existing file, a
  path under a file, a name longer than the file system allows (`PC_NAME_MAX`, 255 bytes here) or a path
  longer than `PC_PATH_MAX` less `RESERVE` bytes for the files a run writes below it, a place where nothing
  can be created (`/proc`, `/sys`, a read-only file system, missing permissions).  Directories made for a
  claim that then fails are removed again: nothing is half-written.

`python -m nmr_formation.outdir new BASE` claims a fresh BASE (or BASE-2, ...), prints it and releases it
(what `make demo` writes into).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import fnmatch
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional

MANIFEST = '.nmr_formation.json'
RESERVE = 1024               # bytes of path kept free below an output directory for the files written in it
MAX_NUMBERED = 999           # DIR-2 .. DIR-999 are tried for a free default name
ANALYSIS_FILES = ('summary.json', 'timeseries.csv', 'report.md', 'report.html', '*.png', '*.gif')   # what analyze writes


class OutDirError(Exception):
    """An output directory that cannot or must not be used; str() is one line (the CLI exits 2)."""


def _short(path, keep: int = 80) -> str:
    text = os.fspath(path)
    return text if len(text) <= keep else f'{text[:keep // 2]}...{text[-keep // 2:]} ({len(text)} characters)'


def numbered(path, k: int) -> Path:
    """DIR-k, counting on from an existing suffix: numbered('out/run-2', 2) is out/run-3."""
    p = Path(path)
    stem, sep, num = p.name.rpartition('-')
    if sep and stem and num.isdigit():
        return p.with_name(f'{stem}-{int(num) + k - 1}')
    return p.with_name(f'{p.name}-{k}')


def free_name(path) -> Path:
    """The first numbered sibling of `path` that does not exist (for the hint of a refusal)."""
    for k in range(2, MAX_NUMBERED + 1):
        candidate = numbered(path, k)
        if not os.path.lexists(candidate):
            return candidate
    return Path(path).with_name(f'{Path(path).name}-{time.strftime("%Y%m%d-%H%M%S")}')


def _limit(path: Path, name: str, default: int) -> int:
    with contextlib.suppress(OSError, ValueError):
        return int(os.pathconf(path, name))
    return default


def fs_limits(path) -> tuple[int, int]:
    """(NAME_MAX, PATH_MAX) of the file system `path` is (or would be) on: its nearest existing ancestor's;
    255 and 4096 where the system does not say."""
    probe = os.path.abspath(os.fspath(path) or '.')
    while not os.path.isdir(probe) and probe != os.path.dirname(probe):
        probe = os.path.dirname(probe)
    return _limit(probe, 'PC_NAME_MAX', 255), _limit(probe, 'PC_PATH_MAX', 4096)


def check_path(path, what: str = '--out') -> Path:
    """Refuse (OutDirError) a path that cannot be an output directory, before anything is written: empty,
    an existing non-directory, under a file, a name or a path too long.  Returns the absolute path."""
    text = os.fspath(path)
    if not text.strip():
        raise OutDirError(f'{what}: empty path; name a directory')
    if '\0' in text:
        raise OutDirError(f'{what} {_short(text)!r}: contains a NUL character')
    p = Path(os.path.abspath(text))
    ancestor = p
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if ancestor != p and not ancestor.is_dir():
        raise OutDirError(f'{what} {_short(text)}: {_short(ancestor)} is a file, not a directory; '
                          'choose a path under a directory')
    if os.path.lexists(p) and not p.is_dir():
        raise OutDirError(f'{what} {_short(text)}: is a file, not a directory; name a new directory, e.g. '
                          f'{what} {_short(free_name(text))}')
    name_max, path_max = fs_limits(p)
    for part in p.parts:
        if len(os.fsencode(part)) > name_max:
            raise OutDirError(f'{what} {_short(text)}: the name {_short(part, 40)!r} is '
                              f'{len(os.fsencode(part))} bytes, longer than the file system allows ({name_max})')
    if len(os.fsencode(str(p))) > path_max - RESERVE:
        raise OutDirError(f'{what} {_short(text)}: the absolute path is {len(os.fsencode(str(p)))} bytes; at most '
                          f'{path_max - RESERVE} (the system limit {path_max} less {RESERVE} for the files below it)')
    return p


def _oserror(what: str, path, err: OSError, doing: str) -> OutDirError:
    return OutDirError(f'{what} {_short(path)}: cannot {doing}: {err.strerror or err}')


def read_manifest(directory) -> dict:
    """The manifest of an output directory ({} if none or unreadable)."""
    with contextlib.suppress(OSError, ValueError):
        data = json.loads((Path(directory) / MANIFEST).read_text() or '{}')
        return data if isinstance(data, dict) else {}
    return {}


def _pid_alive(pid) -> bool:
    try:
        with open(f'/proc/{int(pid)}/stat') as fh:
            return fh.read().rsplit(')', 1)[1].split()[0] not in ('Z', 'X')
    except (OSError, IndexError, ValueError, TypeError):
        return False


def _describe(directory: Path, entries: list[str], prior: dict) -> str:
    """What an output directory holds, in a few words."""
    if prior.get('kind'):
        desc = f"the {prior['kind']} of {prior.get('source') or 'an earlier command'}"
        if prior.get('started'):
            desc += f" ({prior['started']}"
            if prior.get('state') == 'running':
                desc += f", left unfinished by pid {prior.get('pid')}, which is gone"
            elif prior.get('state'):
                desc += f", {prior['state']}"
            desc += ')'
        return desc
    if 'run.json' in entries:
        return 'an earlier run (run.json)'
    if 'summary.json' in entries:
        return 'earlier results (summary.json)'
    shown = ', '.join(sorted(entries)[:3]) + (', ...' if len(entries) > 3 else '')
    return f'{len(entries)} entries ({shown})'


def _bag_key(path) -> str:
    return os.path.realpath(os.fspath(path))


class Claim:
    """An output directory held by this process: `path` (as given), `created` (made by this claim),
    `replaced` (the analysis files found in it when it was claimed, for `analyze`).  Use as a context
    manager, or call `finish()`; `state` ('done' / 'failed') is what the manifest will say.

    A claim of a directory that another command wrote (`analyze` in a run's directory) keeps that
    command's manifest and records itself under `analysis` in it."""

    def __init__(self, path: Path, fd: int, created: bool, manifest: dict, what: str, replaced=(),
                 made_manifest: bool = True, annotate: bool = False, prior_text: str = ''):
        self.path, self._fd, self.created, self.manifest, self.what = path, fd, created, manifest, what
        self.replaced = list(replaced)
        self.made_manifest, self.annotate, self._prior_text = made_manifest, annotate, prior_text
        self.state = 'done'

    def _entry(self) -> dict:
        return self.manifest.setdefault('analysis', {}) if self.annotate else self.manifest

    def _write(self, text: Optional[str] = None) -> None:
        data = (json.dumps(self.manifest, indent=2) + '\n' if text is None else text).encode()
        os.lseek(self._fd, 0, os.SEEK_SET)
        os.ftruncate(self._fd, 0)
        os.write(self._fd, data)

    def update(self, **info) -> None:
        self._entry().update(info)
        if self._fd is not None:
            with contextlib.suppress(OSError):
                self._write()

    def finish(self, state: Optional[str] = None, **info) -> None:
        """Record how the command ended in the manifest and release the lock."""
        if self._fd is None:
            return
        self.update(state=state or self.state, ended=_now(), **info)
        os.close(self._fd)                    # drops the flock
        self._fd = None

    def abandon(self) -> None:
        """The command wrote nothing: the manifest as it was (removed if this claim made it), the
        directory removed if this claim made it."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            if self.made_manifest:
                os.unlink(self.path / MANIFEST)
            else:
                self._write(self._prior_text)
        os.close(self._fd)
        self._fd = None
        if self.created:
            with contextlib.suppress(OSError):
                os.rmdir(self.path)

    def remove_stale(self, written) -> list[str]:
        """After a re-analysis: remove the earlier analysis' files that this one did not write."""
        keep = {os.path.realpath(w) for w in written}
        gone = []
        for name in self.replaced:
            p = self.path / name
            if os.path.realpath(p) not in keep and p.is_file():
                with contextlib.suppress(OSError):
                    p.unlink()
                    gone.append(name)
        return gone

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.finish()
        elif self._wrote_nothing():
            self.abandon()
        else:
            self.finish('failed', error=f'{exc_type.__name__}: {exc}'[:500])
        return False

    def _wrote_nothing(self) -> bool:
        if self.annotate or self.replaced:
            return False
        with contextlib.suppress(OSError):
            return os.listdir(self.path) == [MANIFEST]
        return False


def _now() -> str:
    return time.strftime('%Y-%m-%dT%H:%M:%S%z')


def _lock(directory: Path, what: str, text: str) -> tuple[int, bool]:
    """Open and flock the manifest of `directory` (creating it if need be): (fd, whether it was created).
    OutDirError if another process holds it."""
    mpath = directory / MANIFEST
    for _ in range(5):
        created = False
        try:
            fd = os.open(mpath, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            created = True
        except FileExistsError:
            try:
                fd = os.open(mpath, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)
            except FileNotFoundError:
                continue                     # removed in between: try again
            except OSError as err:
                raise _oserror(what, directory, err, 'open its lock file') from None
        except OSError as err:
            raise _oserror(what, directory, err, 'write there') from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise _oserror(what, directory, err, 'lock it') from None
            holder = read_manifest(directory)
            for _ in range(20):              # the holder writes its manifest right after taking the lock
                if holder.get('pid'):
                    break
                time.sleep(0.05)
                holder = read_manifest(directory)
            raise OutDirError(f"{what} {_short(text)}: in use by pid {holder.get('pid', '?')} "
                              f"({holder.get('kind', 'another command')} of {holder.get('source', '?')}, since "
                              f"{holder.get('started', '?')}); wait for it or choose another, e.g. "
                              f'{what} {_short(free_name(text))}') from None
        try:                                  # the file we locked is still the one in the directory
            same = os.stat(mpath, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except OSError:
            same = False
        if same:
            return fd, created
        os.close(fd)
    raise OutDirError(f'{what} {_short(directory)}: its lock file keeps changing; is another command using it?')


def _makedirs(p: Path, what: str) -> list[Path]:
    """Make the missing parents of p (not p); the ones made, outermost first."""
    missing = []
    q = p.parent
    while not os.path.lexists(q) and q != q.parent:
        missing.append(q)
        q = q.parent
    made = []
    for d in reversed(missing):
        try:
            os.mkdir(d)
        except FileExistsError:
            continue
        except OSError as err:
            _rmdirs(made)
            raise _oserror(what, p, err, f'create {_short(d)}') from None
        made.append(d)
    return made


def _rmdirs(made: list[Path]) -> None:
    for d in reversed(made):
        with contextlib.suppress(OSError):
            os.rmdir(d)


ReplacePolicy = Callable[[Path, list, dict], Optional[list]]


def claim(path, kind: str, source=None, what: str = '--out',
          may_replace: Optional[ReplacePolicy] = None) -> Claim:
    """Claim the output directory `path` for this process (see the module doc); OutDirError if it must not
    be used.  `may_replace(dir, entries, manifest)` may accept a non-empty directory by returning the
    entries the command will replace (`analyze`)."""
    text = os.fspath(path)
    absolute = check_path(text, what)
    made = _makedirs(absolute, what)
    fd, created, made_manifest = None, False, False
    try:
        try:
            os.mkdir(absolute)
            created = True
        except FileExistsError:
            if not absolute.is_dir():
                raise OutDirError(f'{what} {_short(text)}: is a file, not a directory; name a new directory, '
                                  f'e.g. {what} {_short(free_name(text))}') from None
        except OSError as err:
            raise _oserror(what, text, err, 'create it') from None
        fd, made_manifest = _lock(absolute, what, text)
        prior_text = '' if made_manifest else _read_fd(fd)
        prior = _parse(prior_text)
        try:
            entries = [e for e in os.listdir(absolute) if e != MANIFEST]
        except OSError as err:
            raise _oserror(what, text, err, 'list it') from None
        replaced, annotate = [], False
        if not entries and prior.get('state') in ('done', 'failed'):
            entries = [MANIFEST]              # claimed by a command that ended (a `make demo` directory)
        if entries:
            accepted = may_replace(absolute, entries, prior) if may_replace is not None else None
            if accepted is None:
                raise OutDirError(f'{what} {_short(text)}: holds {_describe(absolute, entries, prior)}; not '
                                  f'overwriting it: choose a new directory, e.g. {what} {_short(free_name(text))}')
            replaced = accepted
            annotate = prior.get('kind', 'run' if 'run.json' in entries else kind) != kind
        entry = {'kind': kind, 'source': None if source is None else str(source), 'command': ' '.join(sys.argv),
                 'pid': os.getpid(), 'started': _now(), 'state': 'running'}
        if annotate:
            manifest = dict(prior)
            manifest['analysis'] = {k: v for k, v in entry.items() if k != 'kind'}
        else:
            manifest = entry
        c = Claim(Path(text), fd, created, manifest, what, replaced, made_manifest, annotate, prior_text)
        try:
            c._write()
        except OSError as err:
            raise _oserror(what, text, err, 'write its lock file') from None
        return c
    except BaseException:
        if fd is not None:
            with contextlib.suppress(OSError):
                if made_manifest:
                    os.unlink(absolute / MANIFEST)
            os.close(fd)
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(absolute)
        _rmdirs(made)
        raise


def _read_fd(fd: int) -> str:
    with contextlib.suppress(OSError):
        os.lseek(fd, 0, os.SEEK_SET)
        chunks = []
        while True:
            b = os.read(fd, 65536)
            if not b:
                break
            chunks.append(b)
        return b''.join(chunks).decode(errors='replace')
    return ''


def _parse(text: str) -> dict:
    with contextlib.suppress(ValueError):
        data = json.loads(text or '{}')
        return data if isinstance(data, dict) else {}
    return {}


def claim_fresh(base, kind: str, source=None, what: str = '--out') -> Claim:
    """A default output directory: `base` if it is new or empty, else the first free numbered sibling."""
    first_error = None
    for k in range(1, MAX_NUMBERED + 1):
        candidate = Path(base) if k == 1 else numbered(base, k)
        if k > 1 and os.path.lexists(candidate):
            continue
        try:
            return claim(candidate, kind, source, what)
        except OutDirError as err:
            if not os.path.isdir(candidate):
                raise                      # not a taken name but a path that cannot be made
            first_error = first_error or err
    raise OutDirError(f'{base}: {MAX_NUMBERED} numbered directories taken; name one with {what} '
                      f'({first_error})')


def analysis_policy(bag, default_dir=None) -> ReplacePolicy:
    """`analyze`'s `may_replace`: a non-empty directory is accepted when it holds the analysis of the same
    recording (`bag`, its directory or .mcap file) -- the run's own directory, or an earlier `analyze` of
    it -- or, being the default directory beside a bag (`default_dir`), when nothing there has an analysis
    file's name.  Returns the analysis files it will replace."""
    key = _bag_key(bag)

    def analysis_files(entries):
        return sorted(e for e in entries if any(fnmatch.fnmatch(e, pat) for pat in ANALYSIS_FILES))

    def policy(directory: Path, entries: list, prior: dict):
        kind = prior.get('kind')
        ours = analysis_files(entries)
        if kind == 'analysis':
            return ours if prior.get('source') and _bag_key(prior['source']) == key else None
        if kind not in (None, 'run'):
            return None                           # a simulation, a demo: not derived from this bag
        run_bag = None
        if 'run.json' in entries:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                run_bag = json.loads((directory / 'run.json').read_text()).get('bag')
            if run_bag and _bag_key(run_bag) == key:
                return ours                       # the run's own directory: its analysis is derived data
            return None                           # another run's directory (or one without a recording)
        if kind == 'run':
            return None
        if default_dir is not None and _bag_key(directory) == _bag_key(default_dir) and not ours:
            return []                             # beside a bare bag: nothing would be replaced
        return None
    return policy


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2 or argv[0] != 'new':
        print('usage: python -m nmr_formation.outdir new BASE   (claims BASE or BASE-2, ..., prints it)',
              file=sys.stderr)
        return 2
    try:
        c = claim_fresh(argv[1], 'demo', source='make demo', what='OUT')
    except OutDirError as err:
        print(f'error: {err}', file=sys.stderr)
        return 2
    c.finish()
    print(c.path)
    return 0


if __name__ == '__main__':
    sys.exit(main())
