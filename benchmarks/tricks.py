"""Each speed trick in a learner's core functions against its plain form, in one process.

A trick stays in the learner only with a measured gain (benchmarks/README.md); the plain forms
here give the same numbers (tests/test_benchmarks.py checks the weights agree):
  rebrac-inputs  rebrac.update, the actor's loss backpropagated into the actor only
                 (`backward(inputs=...)`), against a plain `backward()` that also fills the
                 critics' gradients (which the next critic step discards);
  rebrac-relu    rebrac.update with in-place ReLUs (actor and critics) against out-of-place ones;
  drqv2-h*-inputs  drqv2.update at --hidden-dim 256 and 1024, the same for its actor step;
  drqv2-h*-relu  drqv2.update, in-place ReLUs in the actor's and critics' MLPs against
                 out-of-place.
Each pair runs interleaved in rounds on the same batches; the median over rounds is reported
(ms per update) with the plain form's time over the trick's.

Example: OMP_NUM_THREADS=1 python benchmarks/tricks.py --rounds 10
"""

from __future__ import annotations

import contextlib
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bookkeeping as bk  # noqa: E402
import drqv2  # noqa: E402
import rebrac  # noqa: E402


@dataclass
class Config:
    rounds: int = 10
    updates_per_round: int = 20
    threads: int = 1
    only: tuple[str, ...] = ()
    """run only these measurements (default: all)"""


@contextlib.contextmanager
def plain_backward():
    """`loss.backward(inputs=...)` as a plain `loss.backward()` inside the block."""
    real = torch.Tensor.backward

    def backward(self, gradient=None, retain_graph=None, create_graph=False, inputs=None):
        real(self, gradient, retain_graph, create_graph)

    torch.Tensor.backward = backward
    try:
        yield
    finally:
        torch.Tensor.backward = real


@contextlib.contextmanager
def out_of_place_relu(*modules: nn.Module):
    """In-place ReLUs (nn.ReLU(inplace=True) and Tensor.relu_) as out-of-place ones."""
    relus = [m for module in modules for m in module.modules() if isinstance(m, nn.ReLU)]
    for m in relus:
        m.inplace = False
    real = torch.Tensor.relu_
    torch.Tensor.relu_ = torch.Tensor.relu
    try:
        yield
    finally:
        torch.Tensor.relu_ = real
        for m in relus:
            m.inplace = True


def timed(pairs: dict, cfg: Config) -> dict:
    """{name: (trick, plain)} of zero-argument callables (one round each) -> median ms each."""
    times = {name: ([], []) for name in pairs}
    for trick, plain in pairs.values():  # warm-up
        trick(), plain()
    for _ in range(cfg.rounds):
        for name, fns in pairs.items():
            for k, fn in enumerate(fns):
                t0 = time.perf_counter()
                fn()
                times[name][k].append((time.perf_counter() - t0) / cfg.updates_per_round * 1e3)
    return {name: tuple(statistics.median(t) for t in ts) for name, ts in times.items()}


def trick_pairs(name: str, run, agent) -> dict:
    """`run` (a round of a learner's updates) against it with a plain backward, and against it
    with out-of-place ReLUs in the agent's actor and critics."""

    def run_plain_backward():
        with plain_backward():
            run()

    def run_out_of_place():
        with out_of_place_relu(agent.actor, agent.critic, agent.critic_target):
            run()

    return {f"{name}-inputs": (run, run_plain_backward), f"{name}-relu": (run, run_out_of_place)}


def rebrac_pairs(cfg: Config) -> dict:
    args = rebrac.resolve(rebrac.Args(env="hopper-medium-v2"))  # batch 1024, CORL's MuJoCo
    d, a, n = 11, 3, 200_000
    agent = rebrac.make_agent(d, a, args)
    rows = torch.randn(n, 2 * d + 2 * a + 2)
    rows[:, d + a + 1] = 1.0
    gen = torch.Generator().manual_seed(0)
    idx = [
        torch.randint(n, (args.batch_size,), generator=gen) for _ in range(cfg.updates_per_round)
    ]

    def run():
        for step, i in enumerate(idx, 1):
            rebrac.update(agent, rows[i], args, step)

    return trick_pairs("rebrac", run, agent)


def drqv2_batch(b: int, gen: torch.Generator) -> tuple:
    """A synthetic state batch: obs, action, n-step return, discount, next obs."""
    obs, act = torch.randn(b, 39, generator=gen), torch.rand(b, 4, generator=gen) * 2 - 1
    return obs, act, torch.randn(b, generator=gen), torch.full((b,), 0.9**3), obs.roll(1, 0)


def drqv2_pairs(cfg: Config, hidden: int) -> dict:
    args = drqv2.resolve(drqv2.Args(hidden_dim=hidden))
    agent = drqv2.make_agent((39,), 4, args)
    gen = torch.Generator().manual_seed(0)
    batches = [drqv2_batch(args.batch_size, gen) for _ in range(cfg.updates_per_round)]

    def run():
        for batch in batches:
            drqv2.update(agent, batch, args)

    return trick_pairs(f"drqv2-h{hidden}", run, agent)


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    pairs = {**rebrac_pairs(cfg), **drqv2_pairs(cfg, 256), **drqv2_pairs(cfg, 1024)}
    pairs = {k: v for k, v in pairs.items() if not cfg.only or any(o in k for o in cfg.only)}
    med = timed(pairs, cfg)
    for name, (trick, plain) in med.items():
        print(f"{name:>20}: trick {trick:7.2f} ms, plain {plain:7.2f} ms per update: "
              f"plain / trick {plain / trick:.3f}")  # fmt: skip
    return med


if __name__ == "__main__":
    config = tyro.cli(Config)
    print(bk.machine_line())
    main(config)
