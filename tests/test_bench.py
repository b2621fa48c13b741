"""`make bench`'s model benchmark runs end to end on tiny settings and ends with its machine-readable line."""

from __future__ import annotations

import re

from taxpose_cli import bench


def test_quick_bench_passes_its_accuracy_check_and_prints_the_bench_line(capsys):
    rc = bench.main(["--quick", "--precisions", "fp32,bf16", "--threads", "2"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, "\n".join(out)
    m = re.fullmatch(r"bench: train_step_s=([\d.]+) infer_ms=([\d.]+) peak_rss_mb=(\d+)", out[-1])
    assert m, out[-1]
    train_s, infer_ms, rss = float(m[1]), float(m[2]), int(m[3])
    assert 0 < train_s < 60 and 0 < infer_ms < 10_000 and rss > 100
    assert any("accuracy check" in line for line in out)
    assert sum(" ok " in line for line in out) == 2  # both precisions within 1° and 5 mm of fp32
