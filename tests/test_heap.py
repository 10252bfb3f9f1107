"""physlabel/heap.py: freed image-sized buffers stay in the heap, so their pages are not
faulted in again for every view."""
import subprocess
import sys

import pytest

from physlabel.heap import keep_freed_buffers

# One "view" of the query loop's buffers (a 512 px BGR view, its part map, four 336 px
# panels), allocated, written and freed over and over: page faults per view.
_LOOP = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from physlabel.heap import keep_freed_buffers
    assert keep_freed_buffers()
def view():
    held = [np.ones(n, np.uint8) for n in (512 * 512 * 3, 512 * 512, 336 * 336 * 3, 336 * 336 * 3, 336 * 336 * 3, 336 * 336)]
    del held
view()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    view()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50)
"""


def _faults_per_view(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _LOOP, mode], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def test_freed_view_buffers_are_not_faulted_in_again():
    if not keep_freed_buffers():
        pytest.skip("not glibc's malloc: nothing to tune")
    untuned, tuned = _faults_per_view("default"), _faults_per_view("tuned")
    assert untuned > 100  # the pattern does fault without the tuning (~500 pages a view here)
    assert tuned < untuned / 20

