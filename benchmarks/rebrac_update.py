"""Time one ReBRAC update: rebrac.py's, a straightforward port of CORL's, and the GEMM limit.

All three run in one process on the same batch indices and shapes, interleaved in rounds (the
machine is shared, so the median over rounds is reported, and the minimum too):
  (a) ours: rebrac.update on rebrac.make_agent (fused Adam, the actor's backward into the actor
      only), batches gathered from one packed tensor;
  (b) port: the same networks (same initial weights) in a straightforward port of CORL's JAX
      update: PyTorch's default (single-tensor) Adam, six per-field gathers, F.mse_loss, a plain
      `actor_loss.backward()` (which also fills the critics' gradients), `.item()` logging every
      step. Checked to give the same weights and targets as (a) after a few updates;
  (c) limit: only the GEMMs of an average update (the critic step every time, the actor step every
      second time: forward and backward of every layer that needs it), each one torch.mm into a
      preallocated output: the FLOP-bound time of this CPU.
A "ms per update" is the mean over a round of updates, actor steps included.

Example: OMP_NUM_THREADS=1 python benchmarks/rebrac_update.py --batch-size 1024
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bookkeeping as bk  # noqa: E402
import offline_data  # noqa: E402
import rebrac  # noqa: E402


@dataclass
class Config:
    obs_dim: int = 11
    """observation size (hopper 11, halfcheetah/walker2d 17)"""
    act_dim: int = 3
    batch_size: int = 1024
    """1024: CORL's MuJoCo ReBRAC; 256: the tuned preset, Adroit, AntMaze, TD3+BC"""
    hidden: int = 256
    n_transitions: int = 200_000
    rounds: int = 10
    updates_per_round: int = 20
    threads: int = 1


# ----- (b) a straightforward port -----
class PortReBRAC:
    def __init__(self, agent: rebrac.Agent, args: rebrac.Args):
        self.args, n = args, args.n_layers
        self.actor = nn.Sequential()
        for k, layer in enumerate(agent.actor.layers):
            lin = nn.Linear(layer.in_features, layer.out_features)
            lin.load_state_dict(layer.state_dict())
            self.actor.append(lin)
            self.actor.append(nn.ReLU() if k < n else nn.Tanh())
        self.critics = _copy(agent.critic.qs).requires_grad_(True)
        self.actor_t = _copy(self.actor)
        self.critics_t = _copy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=args.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=args.critic_lr)
        self.step = 0

    def q(self, critics, s, a):
        return [c(torch.cat([s, a], -1)).squeeze(-1) for c in critics]

    def train(self, batch: list[torch.Tensor]) -> dict:
        s, a, r, s2, a2, done = batch
        args = self.args
        self.step += 1
        with torch.no_grad():
            noise = (torch.randn_like(a) * args.policy_noise).clamp(
                -args.noise_clip, args.noise_clip
            )
            a_next = (self.actor_t(s2) + noise).clamp(-1, 1)
            q_next = torch.minimum(*self.q(self.critics_t, s2, a_next))
            q_next = q_next - args.critic_bc * ((a_next - a2) ** 2).sum(-1)
            y = r + (1 - done) * args.gamma * q_next
        q1, q2 = self.q(self.critics, s, a)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        log = {"critic_loss": critic_loss.item()}
        if (self.step - 1) % args.policy_freq == 0:
            pi = self.actor(s)
            q = torch.minimum(*self.q(self.critics, s, pi))
            lam = 1 / q.abs().mean().detach()
            actor_loss = (args.actor_bc * ((pi - a) ** 2).sum(-1) - lam * q).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            with torch.no_grad():  # CORL: the actor target moves toward the pre-update actor
                for p, pt in zip(self.actor.parameters(), self.actor_t.parameters(), strict=True):
                    pt.data.mul_(1 - args.tau).add_(args.tau * p.data)
            self.actor_opt.step()
            with torch.no_grad():
                for p, pt in zip(
                    self.critics.parameters(), self.critics_t.parameters(), strict=True
                ):
                    pt.data.mul_(1 - args.tau).add_(args.tau * p.data)
            log["actor_loss"] = actor_loss.item()
        return log


def _copy(module: nn.Module) -> nn.Module:
    import copy

    return copy.deepcopy(module).requires_grad_(False)


def check_port(args, d, a, packed, fields, indices) -> None:
    """(b) must reproduce (a): same weights and targets after a few updates (same init, noise)."""
    torch.manual_seed(1)
    agent = rebrac.make_agent(d, a, args)
    port = PortReBRAC(agent, args)
    for step, idx in enumerate(indices[:4], start=1):
        torch.manual_seed(step)
        rebrac.update(agent, packed.index_select(0, idx), args, step)
        torch.manual_seed(step)
        port.train([f[idx] for f in fields])
    for layer, lin in zip(agent.actor.layers, port.actor[::2], strict=True):
        torch.testing.assert_close(layer.weight, lin.weight, rtol=1e-4, atol=1e-5)
    for ours, theirs in zip(agent.critic.parameters(), port.critics.parameters(), strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5)
    for layer, lin in zip(agent.actor_target.layers, port.actor_t[::2], strict=True):
        torch.testing.assert_close(layer.weight, lin.weight, rtol=1e-4, atol=1e-5)
    targets = zip(agent.critic_target.parameters(), port.critics_t.parameters(), strict=True)
    for ours, theirs in targets:
        torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5)


# ----- (c) the GEMMs of an average update -----
def net_gemms(rows, dims, weight_grads: bool, input_grad: bool) -> list[tuple[int, int, int]]:
    """(m, k, n) of forward X·W and of backward dW = Xᵀ·dY (if weight_grads) and dX = dY·Wᵀ (for
    every layer but the first, and the first too if input_grad)."""
    out = []
    for k, (fi, fo) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        out.append((rows, fi, fo))
        out += [(fi, rows, fo)] if weight_grads else []
        out += [(rows, fo, fi)] if (weight_grads or input_grad) and (k > 0 or input_grad) else []
    return out


def update_gemms(b, d, a, h, n_layers) -> tuple[list, list]:
    """GEMMs of the critic step (every update) and of the actor step (every second update)."""
    actor, critic = [d] + [h] * n_layers + [a], [d + a] + [h] * n_layers + [1]
    critic_step = net_gemms(b, actor, False, False)  # target policy on s'
    critic_step += 2 * net_gemms(b, critic, False, False)  # both target critics
    critic_step += 2 * net_gemms(b, critic, True, False)  # both critics, forward and backward
    actor_step = net_gemms(b, actor, True, False)  # the actor, forward and backward
    actor_step += 2 * net_gemms(b, critic, False, True)  # both critics, gradient to π(s) only
    return critic_step, actor_step


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    d, a, b = cfg.obs_dim, cfg.act_dim, cfg.batch_size
    args = rebrac.resolve(rebrac.Args(env="hopper-medium-v2", batch_size=b, hidden_dim=cfg.hidden))
    agent = rebrac.make_agent(d, a, args)
    port = PortReBRAC(agent, args)
    packed = torch.randn(cfg.n_transitions, 2 * d + 2 * a + 2).clamp(-1, 1)
    packed[:, d + a + 1] = (torch.rand(cfg.n_transitions) > 0.01).float()  # mask
    o, act, r, m, o2, a2 = offline_data.split_batch(packed, d, a)
    fields = [o.clone(), act.clone(), r.clone(), o2.clone(), a2.clone(), 1.0 - m]
    gen = torch.Generator().manual_seed(0)
    indices = [
        torch.randint(cfg.n_transitions, (b,), generator=gen) for _ in range(cfg.updates_per_round)
    ]
    check_port(args, d, a, packed, fields, indices)
    critic_g, actor_g = update_gemms(b, d, a, cfg.hidden, args.n_layers)

    def mats(gemms):
        return [(torch.randn(m_, k), torch.randn(k, n), torch.empty(m_, n)) for m_, k, n in gemms]

    critic_m, actor_m = mats(critic_g), mats(actor_g)
    step = [0]

    def ours():
        for idx in indices:
            step[0] += 1
            rebrac.update(agent, packed.index_select(0, idx), args, step[0])

    def straightforward_port():
        for idx in indices:
            port.train([f[idx] for f in fields])

    def limit():
        for i in range(len(indices)):
            for x, w, out in critic_m + (actor_m if i % 2 == 0 else []):
                torch.mm(x, w, out=out)

    fns = {"ours": ours, "port": straightforward_port, "limit": limit}
    times = {k: [] for k in fns}
    for fn in fns.values():  # warm-up
        fn()
    for _ in range(cfg.rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / len(indices) * 1e3)
    flops = sum(2 * m_ * k * n for m_, k, n in critic_g) + 0.5 * sum(
        2 * m_ * k * n for m_, k, n in actor_g
    )
    med = {k: statistics.median(v) for k, v in times.items()}
    best = {k: min(v) for k, v in times.items()}
    print(f"shapes: batch {b}, obs {d}, act {a}, hidden {cfg.hidden} x {args.n_layers}; threads "
          f"{cfg.threads}; {flops / 1e9:.3f} GFLOP per average update")  # fmt: skip
    for k in fns:
        print(f"{k:>6}: median {med[k]:6.2f} ms/update (min {best[k]:6.2f})")
    print(f"limit throughput: {flops / med['limit'] / 1e6:.0f} GFLOP/s (median)")
    for stat, s in (("median", med), ("min", best)):
        print(
            f"{stat:>6}: port/ours = {s['port'] / s['ours']:.2f}x, "
            f"ours/limit = {s['ours'] / s['limit']:.2f}x"
        )
    return {"median_ms": med, "min_ms": best, "gflop": flops / 1e9}


if __name__ == "__main__":
    config = tyro.cli(Config)
    print(bk.machine_line())
    main(config)
