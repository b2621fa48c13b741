"""The allocator setting that keeps freed memory mapped: the tensors of a repeated step are reused without page faults.

Measured relative to the same probe without the setting, in this machine's page size: where the allocator keeps
freed blocks mapped by itself (no faults to save) there is nothing to compare and the test says so (a skip).
"""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import resource, sys
if sys.argv[1] == "keep":
    from taxpose_cli.memory import keep_freed_memory
    if not keep_freed_memory():
        print("unsupported")
        sys.exit()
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
    import resource

    def faults(mode: str) -> str:
        return subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                              check=True).stdout.strip()

    kept = faults("keep")
    if kept == "unsupported":
        pytest.skip("not glibc: keep_freed_memory() sets nothing here")
    plain = int(faults("plain"))
    block_pages = 8 * 1024 * 1024 * 4 // resource.getpagesize()  # the 32 MiB product, in pages
    if plain < 10 * block_pages // 2:
        pytest.skip(f"the allocator already reuses freed blocks ({plain} faults in 10 steps): nothing to save")
    assert int(kept) < plain / 4  # kept: at most a fraction of what the plain allocator faults in again
