"""`make bench`'s model benchmark runs end to end on tiny settings and ends with its machine-readable line."""

from __future__ import annotations

import re

from taxpose_cli import bench


def test_quick_bench_passes_its_accuracy_check_and_prints_the_bench_line(capsys):
    # one thread: the suite runs one process a core (make test)
    rc = bench.main(["--quick", "--precisions", "fp32,bf16", "--threads", "1"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, "\n".join(out)
    m = re.fullmatch(r"bench: train_step_s=([\d.]+) infer_ms=([\d.]+) peak_rss_mb=(\d+)", out[-1])
    assert m, out[-1]
    train_s, infer_ms, rss = float(m[1]), float(m[2]), int(m[3])
    assert train_s > 0 and infer_ms > 0 and rss > 100  # no wall-clock bounds: the timings are `make bench`'s to read
    assert any("accuracy check" in line for line in out)
    assert sum(" ok " in line for line in out) == 2  # both precisions within 1° and 5 mm of fp32


def test_kernel_floor_counts_the_dense_products_once_and_leaves_sparse_ones_out():
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sparse CSR is beta
        adj = torch.eye(64).to_sparse_csr()
    a, b = torch.randn(64, 32), torch.randn(32, 16)

    def fn():
        torch.matmul(a, b)  # matmul -> mm: one call
        torch.nn.functional.linear(a, b.t())  # linear -> mm (no bias): another
        adj @ torch.randn(64, 8)  # sparse: not a dense kernel
    floor = bench.kernel_floor(fn)
    assert floor.calls == {("aten::mm", ((64, 32), (32, 16))): 2}
    assert floor.seconds == min(floor.each_on_all_threads, floor.streams_of_one_thread) > 0


def test_kernel_floor_of_a_training_step_sees_the_six_attentions_forward_and_backward():
    import torch

    from taxpose_cli.model.taxpose import ModelConfig, TAXPose

    torch.manual_seed(0)
    model = TAXPose(ModelConfig(emb_dims=32, ff_dims=64, k=8))
    P_a, P_b, T = bench.make_pairs(2, 40)  # 80 points in all: no layer is 80 wide
    calls = bench.kernel_floor(bench.train_step(model, "bf16", P_a, P_b, T), repeats=1).calls
    count = lambda op: sum(n for (name, _), n in calls.items() if name == op)  # noqa: E731
    # two directions × (encoder self, decoder self, cross) attention
    assert count("aten::_scaled_dot_product_flash_attention_for_cpu") == 6
    assert count("aten::_scaled_dot_product_flash_attention_for_cpu_backward") == 6
    assert all((80, 80) not in shapes for _, shapes in calls)  # the sparse k-NN adjacency is left out


def test_the_profiler_prints_nothing(capfd):
    """torch.profiler's C++ side writes "USDT: ... profiler_start" lines straight to fd 2: the bench hides them."""
    import torch

    calls = bench._dense_kernel_calls(lambda: torch.ones(8, 8) @ torch.ones(8, 8))
    assert sum(calls.values()) >= 1
    out, err = capfd.readouterr()
    assert "USDT" not in err and "profiler_st" not in err
