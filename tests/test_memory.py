"""The allocator setting that keeps freed memory mapped: the tensors of a repeated step are reused without page faults."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import resource, sys
if sys.argv[1] == "keep":
    from taxpose_cli.memory import keep_freed_memory
    assert keep_freed_memory()
import torch
torch.set_num_threads(1)
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def step():  # the same large tensors every time, as a training step makes them
    x = torch.randn(8, 1024, 512)
    y = (x @ x.transpose(1, 2)).relu()  # 32 MiB
    return y.sum().item()
for _ in range(3):
    step()
before = faults()
for _ in range(10):
    step()
print(faults() - before)
"""


def test_keep_freed_memory_stops_the_page_faults_of_a_repeated_step():
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
        return int(out.stdout.strip())

    plain, kept = faults("plain"), faults("keep")
    assert plain > 10 * 8192  # glibc maps each freed 32 MiB block afresh: 8192 pages of 4 KiB a step at least
    assert kept < plain / 4  # kept: at most one step's worth faulted in after the warm-up
