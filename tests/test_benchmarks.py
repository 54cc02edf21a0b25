"""The speed benchmarks still run against the code they measure (benchmarks are not tests: this
only checks that they work, at tiny sizes, the cross-checks they make and the fits they report)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
slow = pytest.mark.slow  # the benchmarks at tiny sizes (pytest -m "not slow" skips them)


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@slow
def test_iql_update_benchmark_runs_and_its_hand_written_backward_matches_autograd():
    bench = load("iql_update")
    cfg = bench.Config(hidden=32, n_transitions=500, rounds=1, seeds=2, updates_per_round=5,
                       compile=False)  # fmt: skip
    result = bench.main(cfg)  # check_manual inside raises if (d) and iql.update disagree
    variants = {"ours", "corl_style", "manual", "limit", "stacked_S2", "stacked_S2_bf16"}
    assert set(result["median_ms"]) == variants
    assert all(0 < t < math.inf for t in result["median_ms"].values())
    assert result["gflop"] > 0


@slow
def test_iql_torch_func_variant_runs_the_same_maths():
    """benchmarks/iql_update.py --func: torch.func on nn.Sequential vs iql_stacked's EnsembleMLP."""
    bench = load("iql_update")
    cfg = bench.Config(hidden=16, n_transitions=300, rounds=1, seeds=2, updates_per_round=2,
                       compile=False, func=True)  # fmt: skip
    result = bench.func_comparison(cfg)
    assert set(result["median_ms"]) == {"ensemble_S1", "func_S1", "ensemble_S2", "func_S2"}
    import iql
    import iql_stacked

    args = iql_stacked.resolve(iql_stacked.Args(hidden_dims=(16, 16), steps=4))
    ours = iql_stacked.make_agent(11, 3, args, (0, 1))
    func = bench.FuncIQL(11, 3, (16, 16), 2, args)
    with torch.no_grad():  # the same initial weights
        for params, ens in ((func.v, ours.vf), (func.pi, ours.actor.net), (func.q, ours.qf.net)):
            names = [k for k in params if k.endswith("weight")]
            for i, k in enumerate(names):
                params[k].copy_(ens.weights[i].transpose(1, 2))
                params[k.replace("weight", "bias")].copy_(ens.biases[i][:, 0])
        func.q_t = {k: v.clone() for k, v in func.q.items()}
    for batch in torch.randn(3, 2, 32, 2 * 11 + 3 + 2):
        expected, got = iql.update(ours, batch, args), func.update(batch)
        for name, v in got.items():
            torch.testing.assert_close(v, expected[name], rtol=1e-5, atol=1e-6)


@slow
def test_rebrac_update_benchmark_runs_and_its_port_matches_rebrac():
    bench = load("rebrac_update")
    cfg = bench.Config(batch_size=32, hidden=32, n_transitions=500, rounds=1, updates_per_round=4)
    result = bench.main(cfg)  # check_port inside raises if the port and rebrac.update disagree
    assert result["median_ms"] and all(0 < t < math.inf for t in result["median_ms"].values())
    assert result["gflop"] > 0


@slow
def test_each_speed_trick_computes_what_its_plain_form_does():
    """benchmarks/tricks.py's plain forms (a plain backward, out-of-place ReLUs) give the learners'
    numbers, bit for bit: the tricks change speed only."""
    bench = load("tricks")
    import drqv2
    import rebrac

    def same_weights(a, b):
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
            assert torch.equal(x, y)

    args = rebrac.resolve(rebrac.Args(env="hopper-medium-v2", hidden_dim=16, batch_size=32))
    rows = torch.randn(6, 32, 2 * 11 + 2 * 3 + 2)
    for plain in (bench.plain_backward, bench.out_of_place_relu):
        agents = []
        for _ in range(2):
            torch.manual_seed(0)
            agents.append(rebrac.make_agent(11, 3, args))
        for step, batch in enumerate(rows, 1):
            torch.manual_seed(step)
            rebrac.update(agents[0], batch, args, step)
            torch.manual_seed(step)
            nets = (agents[1].actor, agents[1].critic, agents[1].critic_target)
            with plain() if plain is bench.plain_backward else plain(*nets):
                rebrac.update(agents[1], batch, args, step)
        same_weights(agents[0].actor, agents[1].actor)
        same_weights(agents[0].critic, agents[1].critic)

    args = drqv2.resolve(drqv2.Args(hidden_dim=16, batch_size=8))
    batches = [bench.drqv2_batch(8, torch.Generator().manual_seed(k)) for k in range(4)]
    for plain in (bench.plain_backward, bench.out_of_place_relu):
        agents = []
        for _ in range(2):
            torch.manual_seed(0)
            agents.append(drqv2.make_agent((39,), 4, args))
        for k, batch in enumerate(batches):
            torch.manual_seed(k)
            drqv2.update(agents[0], batch, args)
            torch.manual_seed(k)
            nets = (agents[1].actor, agents[1].critic, agents[1].critic_target)
            with plain() if plain is bench.plain_backward else plain(*nets):
                drqv2.update(agents[1], batch, args)
        same_weights(agents[0].actor, agents[1].actor)
        same_weights(agents[0].critic, agents[1].critic)


def test_labeling_cost_slope_fit_recovers_the_exponents_of_a_synthetic_timing_set():
    """benchmarks/labeling_cost.py's fit: times c T (Seg-match-like) and c T^2 (OT-like), with
    3% multiplicative noise and a constant overhead at small T, give slopes 1 and 2."""
    bench = load("labeling_cost")
    rng = np.random.default_rng(0)
    Ts = [125, 250, 500, 1000, 2000, 4000]
    rows = []
    for name, p, c in (("Seg-match", 1, 2e-7), ("OT", 2, 1e-7), ("Min-Dist kd-tree", 1, 5e-6)):
        for d in (17, 29):
            for T in Ts:
                t = c * T**p * np.exp(rng.normal(0, 0.03)) * (d / 17)
                rows.append(dict(labeler=name, T=T, d=d, K=1, median_s=t))
        for K in (5, 10, 20):  # the K sweep (T = 1000): not part of the T fit
            t = K * c * 1000**p * np.exp(rng.normal(0, 0.03))
            rows.append(dict(labeler=name, T=1000, d=17, K=K, median_s=t))
    fits = bench.slopes(rows, "T")
    assert set(fits) == {(n, d) for n in ("Seg-match", "OT", "Min-Dist kd-tree") for d in (17, 29)}
    for (name, _), slope in fits.items():
        assert slope == pytest.approx(2.0 if name == "OT" else 1.0, abs=0.05)
    assert bench.fit_slope([1, 5, 10, 20], [3.0, 15.0, 30.0, 60.0]) == pytest.approx(1.0)
    by_K = bench.slopes(rows, "K")  # with the T sweep's K = 1 point at (1000, 17)
    assert set(by_K) == {(n, 1000, 17) for n in ("Seg-match", "OT", "Min-Dist kd-tree")}
    assert all(slope == pytest.approx(1.0, abs=0.05) for slope in by_K.values())
    with pytest.raises(ValueError, match="two points"):
        bench.fit_slope([1000], [1.0])
    assert any("| OT | 17 | 2.0" in line for line in bench.report(rows))
