"""nmr_formation.allocator: the process keeps its freed memory instead of page-faulting it in again."""
import subprocess
import sys

PROBE = r'''
import resource, sys
import numpy as np
from nmr_formation.allocator import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() and keep_freed_memory()
a = np.ones((21, 2000))
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(300):                 # the engine's pattern: several (stages x robots) temporaries a sample
    b = a * 2.0
    c = b + a
    d = c * b
    del b, c, d
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
'''


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, '-c', PROBE, mode], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


def test_keep_freed_memory_stops_the_page_faults_of_large_temporaries():
    """Three live 336 kB arrays a round: glibc's defaults return them to the kernel each time (tens of
    thousands of faults over 300 rounds); kept, they are reused (a few hundred at most)."""
    kept, default = _faults('keep'), _faults('default')
    assert kept < 1000, kept
    assert default > 10 * max(kept, 100), (default, kept)
