"""The GPU path, tested where a GPU exists (marked `cuda`, skipped without one): each learner
(iql, iql_stacked with --seeds, rebrac, rebrac --td3bc, drqv2 in state mode) runs a few hundred
updates on --device cuda, and its first losses equal those of the same run on the CPU to
float32 rounding."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import drqv2
import iql
import iql_stacked
import rebrac
from tests.d4rl_fixtures import write_tiny_d4rl

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

ENV = "hopper-medium-v2"  # hopper dims (obs 11, act 3): evaluation runs in Hopper-v5
# The tolerance on the first losses. Both runs start from the same weights (built on the CPU with
# one seed, then moved) and, with `cpu_drawn` below, see the same batches and the same noise, so
# their first losses (those of update 1, before or one Adam step after it) differ only by float32
# rounding in other kernels: cuBLAS and the CPU's BLAS sum in other orders, ~1e-6 relative (TF32
# is kept off below). rtol 1e-3 leaves that a 1000x margin and still fails a GPU path that is
# wrong (another init, a dtype, a tensor left on one device, bf16's ~4e-3): those move the losses
# by much more. atol 1e-6 is for a loss that happens to be near zero.
RTOL, ATOL = 1e-3, 1e-6


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "tiny-hopper.hdf5"
    write_tiny_d4rl(path, obs_dim=11, act_dim=3)
    return path


@pytest.fixture
def cpu_drawn(monkeypatch):
    """The learners' torch random numbers (batch indices, target-policy and exploration noise)
    drawn on the CPU, then moved to the device: a CUDA generator (Philox) draws other numbers
    than the CPU's (Mersenne Twister) for one seed, so without this the two runs would sample
    other batches and their first losses would differ by sampling, not by arithmetic. On the CPU
    run this changes nothing. Also float32 matmuls in full precision (no TF32) and the learners'
    deterministic-algorithms switch put back after the test."""
    real_generator, real_randint, real_randn_like = torch.Generator, torch.randint, torch.randn_like

    class CPUGenerator(real_generator):
        def __new__(cls, device=None):
            return super().__new__(cls)

        def __init__(self, device=None):
            pass

    def randint(*args, generator=None, device=None, **kw):
        out = real_randint(*args, generator=generator, **kw)
        return out if device is None else out.to(device)

    def randn_like(x, **kw):
        return real_randn_like(x, device="cpu", **kw).to(x.device)

    monkeypatch.setattr(torch, "Generator", CPUGenerator)
    monkeypatch.setattr(torch, "randint", randint)
    monkeypatch.setattr(torch, "randn_like", randn_like)
    precision = torch.get_float32_matmul_precision()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_float32_matmul_precision("highest")
    yield
    torch.set_float32_matmul_precision(precision)
    torch.use_deterministic_algorithms(deterministic)


def assert_same_start(cpu: dict, cuda: dict) -> None:
    """Same first losses (RTOL, ATOL), every loss of each."""
    assert set(cuda) == set(cpu) and cpu
    assert cuda == pytest.approx(cpu, rel=RTOL, abs=ATOL), {k: (cpu[k], cuda[k]) for k in cpu}


def assert_ran_on_cuda(summary: dict, steps: int) -> None:
    assert summary["config"]["device"] == "cuda" and summary["steps"] == steps
    assert all(math.isfinite(s["normalized_score"]) for s in summary["normalized_scores"])


OFFLINE = dict(env=ENV, reward="oracle", steps=300, eval_every=150, eval_episodes=1,
               eval_max_steps=20, batch_size=32, log_every=50)  # fmt: skip


@pytest.mark.parametrize("kw", [{}, {"seeds": (0, 1)}], ids=["one-seed", "stacked-seeds"])
def test_iql_on_cuda_starts_as_on_the_cpu(kw, tiny, tmp_path, cpu_drawn):
    """summary.json's first_losses (update 1's), per seed; 300 updates on the GPU."""
    runs = {}
    for device in ("cpu", "cuda"):
        learner = iql_stacked if kw else iql
        args = learner.Args(**OFFLINE, dataset=str(tiny), out=str(tmp_path / device),
                            device=device, hidden_dims=(32, 32), **kw)  # fmt: skip
        result = learner.main(args)
        runs[device] = result if isinstance(result, list) else [result]
    assert len(runs["cuda"]) == len(kw.get("seeds", (0,)))
    for cpu, cuda in zip(runs["cpu"], runs["cuda"], strict=True):
        assert_ran_on_cuda(cuda, 300)
        assert_same_start(cpu["first_losses"], cuda["first_losses"])


@pytest.mark.parametrize("kw", [{}, {"td3bc": True}], ids=["rebrac", "td3bc"])
def test_rebrac_on_cuda_starts_as_on_the_cpu(kw, tiny, tmp_path, cpu_drawn):
    """summary.json's first_losses (update 1's: the critic's and the actor's); 300 updates."""
    runs = {}
    for device in ("cpu", "cuda"):
        args = rebrac.Args(**OFFLINE, dataset=str(tiny), out=str(tmp_path / device),
                           device=device, hidden_dim=32, **kw)  # fmt: skip
        runs[device] = rebrac.main(args)
    assert_ran_on_cuda(runs["cuda"], 300)
    assert_same_start(runs["cpu"]["first_losses"], runs["cuda"]["first_losses"])


def test_drqv2_state_on_cuda_starts_as_on_the_cpu(tmp_path, monkeypatch, cpu_drawn):
    """drqv2.py records no first losses (its checkpoint keeps each episode's last ones): those of
    its first update are taken from `update`. random_steps covers the two episodes before the
    first update, so both replays hold the same uniform-random episodes (MuJoCo runs on the CPU
    either way). 1000 env steps: ~200 updates on the GPU, two evaluations."""
    real_update = drqv2.update
    first = {}

    def recording(agent, batch, args):
        losses = real_update(agent, batch, args)
        first.setdefault(args.device, {k: v.item() for k, v in losses.items()})
        return losses

    monkeypatch.setattr(drqv2, "update", recording)
    runs = {}
    for device in ("cpu", "cuda"):
        args = drqv2.Args(task="button-press-topdown-v3", reward="segMatch", steps=1000,
                          eval_every=500, eval_episodes=1, out=str(tmp_path / device),
                          demo_dir=str(tmp_path / "demos"), device=device, batch_size=16,
                          hidden_dim=32, update_after=100,
                          random_steps=2 * drqv2.agent_horizon("button-press-topdown-v3"),
                          log_every=250)  # fmt: skip
        runs[device] = drqv2.main(args)
    assert_ran_on_cuda(runs["cuda"], 1000)
    assert_same_start(first["cpu"], first["cuda"])
