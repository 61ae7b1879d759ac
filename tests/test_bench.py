"""``kittishape benchmark``'s figures on a tiny untrained network (what is checked is their
arithmetic and bookkeeping, never a time)."""

from __future__ import annotations

import math

import pytest
import torch
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.model.config import PRESETS
from kittishape.model.network import TemporalCompletionNet
from kittishape.research.bench import bench_model, model_flops, time_side_by_side


def _tiny() -> TemporalCompletionNet:
    torch.manual_seed(0)
    return TemporalCompletionNet(PRESETS["tiny"]).eval()


def test_flops_scale_with_the_batch():
    net = _tiny()
    one = model_flops(net, 1)
    assert one > 0
    assert model_flops(net, 3) == 3 * one


@pytest.mark.slow
def test_model_rows_are_consistent():
    """One row per batch size (fp32 only where bf16 is not asked for), each with the network's
    own FLOPs and measured, finite timings."""
    net = _tiny()
    rows = bench_model(net, batches=(1, 2), reps=1, bf16=False)
    assert [(r["precision"], r["batch"]) for r in rows] == [("fp32", 1), ("fp32", 2)]
    for r in rows:
        assert r["gflop_per_object"] * 1e9 == model_flops(net, 1)
        for k in ("ms_per_object", "side_by_side_ms", "flop_floor_ms", "matmul_peak_gflops"):
            assert math.isfinite(r[k]) and r[k] > 0, k


def test_side_by_side_leaves_the_callers_thread_count():
    before = torch.get_num_threads()
    assert time_side_by_side(_tiny(), 2, torch.float32, reps=1, workers=2) > 0
    assert torch.get_num_threads() == before


@pytest.mark.slow
def test_benchmark_command_prints_both_timings():
    res = CliRunner().invoke(cli, ["benchmark", "--preset", "tiny", "--no-end-to-end",
                                   "--batches", "1,2", "--reps", "1"])
    assert res.exit_code == 0, res.output
    head = next(line for line in res.output.splitlines() if line.lstrip().startswith("precision"))
    assert {"ms_per_object", "side_by_side_ms", "x_floor", "x_floor_side"} <= set(head.split())
    rows = [line.split() for line in res.output.splitlines()
            if line.split()[:1] == ["fp32"]]
    assert [r[1] for r in rows] == ["1", "2"]
