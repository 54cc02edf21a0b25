"""The speed benchmarks still run against the code they measure (benchmarks are not tests: this
only checks that they work, at tiny sizes, and the cross-checks they make)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_iql_update_benchmark_runs_and_its_hand_written_backward_matches_autograd():
    bench = load("iql_update")
    cfg = bench.Config(hidden=32, n_transitions=500, rounds=1, seeds=2, updates_per_round=5,
                       compile=False)  # fmt: skip
    result = bench.main(cfg)  # check_manual inside raises if (d) and iql.update disagree
    variants = {"ours", "corl_style", "manual", "limit", "stacked_S2", "stacked_S2_bf16"}
    assert set(result["median_ms"]) == variants
    assert all(0 < t < math.inf for t in result["median_ms"].values())
    assert result["gflop"] > 0


def test_rebrac_update_benchmark_runs_and_its_port_matches_rebrac():
    bench = load("rebrac_update")
    cfg = bench.Config(batch_size=32, hidden=32, n_transitions=500, rounds=1, updates_per_round=4)
    result = bench.main(cfg)  # check_port inside raises if the port and rebrac.update disagree
    assert result["median_ms"] and all(0 < t < math.inf for t in result["median_ms"].values())
    assert result["gflop"] > 0
