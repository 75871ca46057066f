"""trainer.keep_freed_memory: a buffer a step frees is reused by the next step without faulting its pages in again."""
import json
import subprocess
import sys

import pytest

from depthbench.allocator import keep_freed_memory

CHILD = """
import json, resource, sys, torch
from depthbench.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "on" else False
net = torch.nn.Sequential(torch.nn.Conv2d(3, 32, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(32, 1, 3, padding=1))
x = torch.rand(4, 3, 228, 304)  # each 32-channel activation and its gradient: 35 MB, over glibc's mmap threshold
faults = []
for _ in range(8):  # training steps: the same buffers allocated, written and freed each step
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    net.zero_grad()
    net(x).square().mean().backward()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"kept": kept, "faults": faults}))
"""


def child(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True).stdout
    return json.loads(out.splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux only")
def test_a_freed_buffer_is_reused_without_page_faults_where_glibc_keeps_it():
    off, on = child("off"), child("on")
    pages = 35 * 2**20 // 4096
    assert min(off["faults"][2:]) > pages  # unmapped on free, so every step faults its buffers' pages in again
    if not on["kept"]:
        pytest.skip("not glibc: keep_freed_memory leaves the allocator as it is")
    # the first steps pay; then freed chunks, coalesced, are reused (glibc's memalign path may take a few steps more)
    assert on["faults"][0] > pages and sum(on["faults"][2:]) < sum(off["faults"][2:]) / 5


def test_it_says_whether_it_applied():
    assert isinstance(keep_freed_memory(), bool)
