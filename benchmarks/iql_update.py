"""Time one IQL update: iql.py's (one seed), iql_stacked.py's (S stacked seeds), a CORL-style one
and the GEMM limit.

All variants run in one process on the same batch indices and at the same shapes, interleaved in
rounds (the machine is shared, so the median over rounds is reported, and the minimum too):
  (a) ours: iql.update on iql.make_agent (nn.Sequential MLPs, fused Adam, one backward for the
      actor and Q, losses left on device), batches gathered from one packed tensor;
  (b) CORL-style: the same networks (same initial weights) written as CORL's
      algorithms/offline/iql.py does: separate Q1/Q2 modules, torch.distributions.Normal,
      three non-fused Adams, CosineAnnealingLR, five per-field gathers, `.item()` logging every
      step, update order V, Q, Polyak, actor;
  (c) limit: only the GEMMs of one update (forward and backward of every layer, same shapes),
      each as one torch.mm into a preallocated output: the FLOP-bound time of this CPU;
  (d) manual: the same update with hand-written backward passes (no autograd, gradients written
      into preallocated buffers, same fused Adam), checked to give the same weights as (a).
      It shows how much of the gap between (a) and (c) is framework overhead.
  (e) stacked: iql.update on iql_stacked.make_agent, `--seeds 0 .. S-1` (S seeds on the member
      axis, each with its own batch), per seed-update, in fp32 eager, with --compile and with
      --precision bf16.

  (f) --func alone: the same update with torch.func (stack_module_state + functional_call + vmap
      over plain nn.Sequential MLPs), against iql_stacked.py's EnsembleMLP, at S = 1 and S =
      --seeds, eager and compiled (the same maths: tests/test_benchmarks.py checks the losses
      agree).

Example: OMP_NUM_THREADS=1 python benchmarks/iql_update.py --rounds 12

Measured 2026-12-16, --func --rounds 10 --updates-per-round 30 --seeds 5 (1 thread, both cores
busy with other training runs, so absolute times are ~2x an idle core's; variants interleaved in
rounds, median ms per seed-update): EnsembleMLP / torch.func S = 1 eager 14.2 / 18.9 (1.33x),
compiled 10.7 / 30.5 (2.87x); S = 5 eager 11.9 / 16.1 (1.35x), compiled 11.1 / 27.0 (2.43x).
torch.func is far outside 5% of the EnsembleMLP, so iql_stacked.py keeps the EnsembleMLP.
(Measured before iql.py became plain IQL on nn.Sequential MLPs: "ours" was then an S = 1 ensemble;
the stacked code did not change.)

Measured 2026-12-15 (Xeon, Sapphire Rapids, 1 thread, the other core idle; median over 12 rounds
of 50 updates, ms per seed-update, three runs; hopper dims, S = 5):
  CORL-style 8.72 / 8.83 / 8.47, ours 7.37 / 7.38 / 7.33, manual 6.72 / 6.93 / 6.65,
  stacked 6.25 / 6.21 / 6.23 (1.39 / 1.42 / 1.36x CORL-style),
  stacked --compile 5.60 / 5.59 / 5.59 (1.56 / 1.58 / 1.52x), stacked bf16 3.10 (2.73x, run 3),
  limit 4.10 / 4.16 / 4.08 (~135 GFLOP/s).
At these shapes the update is bound by the GEMMs plus memory-bound elementwise and Adam passes,
not by framework overhead: at S = 5 the (2S, 256, 256) activations (2.6 MB) exceed the 2 MB L2,
and only --compile, which fuses each bias add with its ReLU, takes a pass off every layer. bf16
is opt-in: see docs/iql.md ("Many seeds in one process") for its learning curves.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import tyro
from torch.distributions import Normal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bookkeeping as bk  # noqa: E402
import iql  # noqa: E402
import iql_stacked  # noqa: E402
import offline_data  # noqa: E402


@dataclass
class Config:
    obs_dim: int = 11
    """observation size (hopper 11, halfcheetah/walker2d 17)"""
    act_dim: int = 3
    batch_size: int = 256
    hidden: int = 256
    n_transitions: int = 200_000
    """synthetic buffer size"""
    rounds: int = 10
    seeds: int = 5
    """S of the stacked-seeds measurement (iql_stacked.py --seeds)"""
    updates_per_round: int = 50
    threads: int = 1
    compile: bool = True
    """also time stacked S with --compile (needs a C++ compiler, ~1 min to compile)"""
    func: bool = False
    """only compare iql_stacked.py's EnsembleMLP with torch.func on nn.Sequential (S = 1, S)"""


# ----- (b) CORL-style update (structure of CORL's algorithms/offline/iql.py) -----
class CorlTwinQ(nn.Module):
    def __init__(self, q1: nn.Module, q2: nn.Module):
        super().__init__()
        self.q1, self.q2 = q1, q2

    def both(self, s, a):
        sa = torch.cat([s, a], 1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)

    def forward(self, s, a):
        return torch.min(*self.both(s, a))


class CorlPolicy(nn.Module):
    def __init__(self, net: nn.Module, log_std: torch.Tensor):
        super().__init__()
        self.net, self.log_std = net, nn.Parameter(log_std.clone())

    def forward(self, s):
        mean = torch.tanh(self.net(s))
        return Normal(mean, torch.exp(self.log_std.clamp(iql.LOG_STD_MIN, iql.LOG_STD_MAX)))


class CorlIQL:
    def __init__(self, agent: iql.Agent, steps: int):
        # the same networks and initial weights as ours, as separate modules
        self.qf = CorlTwinQ(copy.deepcopy(agent.qf.q1), copy.deepcopy(agent.qf.q2))
        self.q_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.vf = copy.deepcopy(agent.vf)
        self.actor = CorlPolicy(copy.deepcopy(agent.actor.net), agent.actor.log_std.data)
        self.v_opt = torch.optim.Adam(self.vf.parameters(), lr=3e-4)
        self.q_opt = torch.optim.Adam(self.qf.parameters(), lr=3e-4)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_opt, steps)

    def train(self, batch) -> dict:
        s, a, r, s2, d = batch
        log = {}
        with torch.no_grad():
            target_q = self.q_target(s, a)
            next_v = self.vf(s2).squeeze(-1)
        v = self.vf(s).squeeze(-1)
        adv = target_q - v
        v_loss = iql.expectile_loss(adv, 0.7)
        log["value_loss"] = v_loss.item()
        self.v_opt.zero_grad()
        v_loss.backward()
        self.v_opt.step()
        targets = r + (1.0 - d) * 0.99 * next_v.detach()
        q1, q2 = self.qf.both(s, a)
        q_loss = sum(nn.functional.mse_loss(q, targets) for q in (q1, q2)) / 2
        log["q_loss"] = q_loss.item()
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        with torch.no_grad():
            for p_t, p in zip(self.q_target.parameters(), self.qf.parameters(), strict=True):
                p_t.data.copy_((1 - 5e-3) * p_t.data + 5e-3 * p.data)
        exp_adv = torch.exp(3.0 * adv.detach()).clamp(max=iql.EXP_ADV_MAX)
        bc_losses = -self.actor(s).log_prob(a).sum(-1)
        policy_loss = torch.mean(exp_adv * bc_losses)
        log["actor_loss"] = policy_loss.item()
        self.actor_opt.zero_grad()
        policy_loss.backward()
        self.actor_opt.step()
        self.sched.step()
        return log


# ----- (d) hand-written backward passes (no autograd) -----
def mlp_params(seq: nn.Sequential) -> tuple[list, list]:
    """An MLP's weights as (in, out) copies (forward x @ W + b) and its biases."""
    lin = [m for m in seq if isinstance(m, nn.Linear)]
    ws = [m.weight.detach().T.clone(memory_format=torch.contiguous_format) for m in lin]
    return ws, [m.bias.detach().clone() for m in lin]


def twin_params(qf: iql.TwinQ) -> tuple[list, list]:
    """The twin critics' weights stacked (2, in, out) and biases (2, 1, out): one bmm per layer."""
    (w1, b1), (w2, b2) = mlp_params(qf.q1), mlp_params(qf.q2)
    ws = [torch.stack(pair) for pair in zip(w1, w2, strict=True)]
    return ws, [torch.stack(pair)[:, None] for pair in zip(b1, b2, strict=True)]


class ManualIQL:
    """Same math as iql.update; weights stored (in, out) so forward is x @ W + b."""

    def __init__(self, agent: iql.Agent):
        self.d, self.a = agent.obs_dim, agent.act_dim
        self.v = mlp_params(agent.vf)
        self.pi = mlp_params(agent.actor.net)
        self.log_std = agent.actor.log_std.detach().clone()
        self.q = twin_params(agent.qf)
        self.qt = ([w.clone() for w in self.q[0]], [b.clone() for b in self.q[1]])
        params = [*self.v[0], *self.v[1], *self.pi[0], *self.pi[1], self.log_std, *self.q[0],
                  *self.q[1]]  # fmt: skip
        for p in params:
            p.requires_grad_(True).grad = torch.zeros_like(p)
        self.v_opt = torch.optim.Adam([*self.v[0], *self.v[1]], lr=3e-4, fused=True)
        self.aq_opt = torch.optim.Adam([{"params": [*self.pi[0], *self.pi[1], self.log_std]},
                                        {"params": [*self.q[0], *self.q[1]]}], lr=3e-4,
                                       fused=True)  # fmt: skip
        self.steps, self.t = 1_000_000, 0

    @staticmethod
    def forward(x, ws, bs):
        hs = [x]
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = torch.baddbmm(b, hs[-1], w) if w.dim() == 3 else torch.addmm(b, hs[-1], w)
            hs.append(h.relu_() if i < len(ws) - 1 else h)
        return hs

    @staticmethod
    def backward(hs, ws, bs, g):
        for i in reversed(range(len(ws))):
            w, b = ws[i], bs[i]
            if w.dim() == 3:
                torch.bmm(hs[i].transpose(1, 2), g, out=w.grad)
                torch.sum(g, 1, keepdim=True, out=b.grad)
                g = torch.bmm(g, w.transpose(1, 2)).mul_(hs[i] > 0) if i > 0 else g
            else:
                torch.mm(hs[i].T, g, out=w.grad)
                torch.sum(g, 0, out=b.grad)
                g = torch.mm(g, w.T).mul_(hs[i] > 0) if i > 0 else g

    @torch.no_grad()
    def train(self, batch: torch.Tensor) -> None:
        d, a, n = self.d, self.a, len(batch)
        obs, act, rew, mask, nxt = offline_data.split_batch(batch, d, a)
        sa = batch[:, : d + a].expand(2, n, d + a)
        q = self.forward(sa, *self.qt)[-1].squeeze(-1).amin(0)
        hv = self.forward(obs, *self.v)
        u = q - hv[-1].squeeze(-1)  # value step: d/dV of mean(|τ - 1(u<=0)| u²)
        self.backward(hv, *self.v, (torch.where(u > 0, 0.7, 0.3) * u * (-2.0 / n))[:, None])
        self.v_opt.step()
        v, next_v = self.forward(torch.cat([obs, nxt]), *self.v)[-1].squeeze(-1).chunk(2)
        w = iql.awr_weights(q - v, 3.0)[:, None]
        hp = self.forward(obs, *self.pi)
        mu, ls = torch.tanh(hp[-1]), self.log_std.clamp(iql.LOG_STD_MIN, iql.LOG_STD_MAX)
        diff, inv_var = act - mu, torch.exp(-2 * ls)  # actor step: d/dμ, d/dlogσ of -w·logπ
        inside = (self.log_std > iql.LOG_STD_MIN) & (self.log_std < iql.LOG_STD_MAX)
        self.log_std.grad.copy_((w * (1 - diff * diff * inv_var)).sum(0) / n * inside)
        self.backward(hp, *self.pi, diff * inv_var * (-w / n) * (1 - mu * mu))
        hq = self.forward(sa, *self.q)  # Q step onto r + γ·mask·V_new(s')
        target = iql.td_target(rew, mask, next_v, 0.99)
        self.backward(hq, *self.q, (hq[-1] - target[None, :, None]) * (2.0 / n))
        self.aq_opt.step()
        self.t += 1
        self.aq_opt.param_groups[0]["lr"] = 1.5e-4 * (1 + math.cos(math.pi * self.t / self.steps))
        torch._foreach_lerp_([*self.qt[0], *self.qt[1]], [*self.q[0], *self.q[1]], 5e-3)


def check_manual(args: iql.Args, d: int, a: int, packed: torch.Tensor, indices) -> None:
    """(d) must reproduce (a): same weights after a few updates from the same start."""
    agent = iql.make_agent(d, a, args)
    manual = ManualIQL(agent)
    for idx in indices[:5]:
        iql.update(agent, packed[idx], args)
        manual.train(packed.index_select(0, idx))
    (vw, vb), (pw, pb), (qw, qb) = (mlp_params(agent.vf), mlp_params(agent.actor.net),
                                    twin_params(agent.qf))  # fmt: skip
    ours = [*vw, *vb, *pw, *pb, agent.actor.log_std.detach(), *qw, *qb]
    theirs = [*manual.v[0], *manual.v[1], *manual.pi[0], *manual.pi[1], manual.log_std]
    theirs += [*manual.q[0], *manual.q[1]]
    assert len(ours) == len(theirs)
    for x, y in zip(ours, theirs, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


# ----- (c) the GEMMs of one update -----
def update_gemms(b: int, d: int, a: int, h: int) -> list[tuple[int, int, int]]:
    """(m, k, n) of every matmul in one update: forward X·W, backward dW = Xᵀ·dY and dX = dY·Wᵀ
    (no dX for the first layer, whose input needs no gradient)."""

    def net(i, o, rows, grad):
        out = []
        for k, (fi, fo) in enumerate([(i, h), (h, h), (h, o)]):
            out.append((rows, fi, fo))
            out += [(fi, rows, fo)] + ([(rows, fo, fi)] if k > 0 else []) if grad else []
        return out

    return (
        2 * net(d + a, 1, b, False)  # Q target, both members
        + net(d, 1, b, True)  # V step
        + net(d, 1, 2 * b, False)  # new V on s and s'
        + net(d, a, b, True)  # actor step
        + 2 * net(d + a, 1, b, True)  # Q step, both members
    )


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    d, a, b = cfg.obs_dim, cfg.act_dim, cfg.batch_size
    args = iql.resolve(iql.Args(env="hopper-medium-v2", hidden_dims=(cfg.hidden, cfg.hidden)))
    agent = iql.make_agent(d, a, args)
    corl = CorlIQL(agent, args.steps)
    manual = ManualIQL(agent)
    packed = torch.randn(cfg.n_transitions, 2 * d + a + 2)
    packed[:, d + a + 1] = (torch.rand(cfg.n_transitions) > 0.01).float()  # mask
    # CORL's buffer layout: one tensor per field (states, actions, rewards, next_states, dones)
    fields = [packed[:, :d], packed[:, d : d + a], packed[:, d + a], packed[:, -d:]]
    fields = [f.clone() for f in fields] + [1.0 - packed[:, d + a + 1]]
    gen = torch.Generator().manual_seed(0)
    n_idx = cfg.updates_per_round
    indices = [torch.randint(cfg.n_transitions, (b,), generator=gen) for _ in range(n_idx)]
    gemms = update_gemms(b, d, a, cfg.hidden)
    mats = [(torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)) for m, k, n in gemms]

    def ours():
        for idx in indices:
            iql.update(agent, packed[idx], args)

    stacked_args = iql_stacked.Args(**dataclasses.asdict(args))
    stacked = iql_stacked.make_agent(d, a, stacked_args, tuple(range(cfg.seeds)))
    bf16 = dataclasses.replace(args, precision="bf16")
    seed_indices = [torch.stack([idx.roll(k) for k in range(cfg.seeds)]) for idx in indices]

    def ours_stacked(run_args):
        losses = iql_stacked.loss_functions(getattr(run_args, "compile", False))

        def run():
            for idx in seed_indices:
                iql.update(stacked, packed[idx], run_args, losses)

        return run

    def corl_style():
        for idx in indices:
            corl.train([f[idx] for f in fields])

    def manual_update():
        for idx in indices:
            manual.train(packed.index_select(0, idx))

    def limit():
        for _ in indices:
            for x, w, out in mats:
                torch.mm(x, w, out=out)

    check_manual(args, d, a, packed, indices)
    fns = {"ours": ours, "corl_style": corl_style, "manual": manual_update, "limit": limit}
    fns |= {
        f"stacked_S{cfg.seeds}": ours_stacked(args),
        f"stacked_S{cfg.seeds}_bf16": ours_stacked(bf16),
    }
    if cfg.compile:
        compiled = dataclasses.replace(stacked_args, compile=True)
        fns[f"stacked_S{cfg.seeds}_compiled"] = ours_stacked(compiled)
    per = {k: cfg.seeds if k.startswith("stacked") else 1 for k in fns}  # seed-updates per call
    times = {k: [] for k in fns}
    for fn in fns.values():  # warm-up
        fn()
    for _ in range(cfg.rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / n_idx / per[name] * 1e3)
    flops = sum(2 * m * k * n for m, k, n in gemms)
    med = {k: statistics.median(v) for k, v in times.items()}
    best = {k: min(v) for k, v in times.items()}
    print(f"shapes: batch {b}, obs {d}, act {a}, hidden {cfg.hidden}; threads {cfg.threads}; "
          f"{len(gemms)} GEMMs, {flops / 1e9:.3f} GFLOP per update")  # fmt: skip
    for k in fns:
        print(f"{k:>17}: median {med[k]:6.2f} ms per seed-update (min {best[k]:6.2f})")
    print(f"limit throughput: {flops / med['limit'] / 1e6:.0f} GFLOP/s (median)")
    for stat, s in (("median", med), ("min", best)):
        print(f"{stat:>6}: corl_style/ours = {s['corl_style'] / s['ours']:.2f}x, "
              f"ours/limit = {s['ours'] / s['limit']:.2f}x, "
              f"manual/limit = {s['manual'] / s['limit']:.2f}x")  # fmt: skip
        for k in fns:
            if k.startswith("stacked"):
                print(f"{'':>6}  corl_style/{k} = {s['corl_style'] / s[k]:.2f}x")
    return {"median_ms": med, "min_ms": best, "gflop": flops / 1e9}


# ----- (f) torch.func: plain nn.Sequential MLPs, stacked by stack_module_state + vmap -----
class FuncIQL:
    """iql.update's maths on ordinary `iql.mlp` networks, S seeds (2S critics) stacked the way
    the library stacks models: torch.func.stack_module_state, functional_call, vmap; the same
    fused Adams (actor + Q in one), cosine schedule and Polyak as iql.update."""

    def __init__(self, d: int, a: int, h: tuple, n_seeds: int, args: iql.Args):
        def stacked(make, n):
            models = [make() for _ in range(n)]
            params, _ = torch.func.stack_module_state(models)
            base = copy.deepcopy(models[0]).to("meta")
            call = lambda p, x: torch.func.functional_call(base, p, (x,))  # noqa: E731
            return params, torch.vmap(call)

        self.v, self.v_fn = stacked(lambda: iql.mlp(d, 1, h), n_seeds)
        self.pi, self.pi_fn = stacked(lambda: iql.mlp(d, a, h), n_seeds)
        self.q, self.q_fn = stacked(lambda: iql.mlp(d + a, 1, h), 2 * n_seeds)
        self.q_t = {k: v.detach().clone() for k, v in self.q.items()}
        self.log_std = torch.zeros(n_seeds, 1, a, requires_grad=True)
        self.d, self.a, self.args = d, a, args
        self.v_opt = torch.optim.Adam(self.v.values(), lr=args.value_lr, fused=True)
        groups = [{"params": [*self.pi.values(), self.log_std], "lr": args.actor_lr},
                  {"params": list(self.q.values()), "lr": args.critic_lr}]  # fmt: skip
        self.aq_opt = torch.optim.Adam(groups, fused=True)
        cosine = lambda t: 0.5 * (1 + math.cos(math.pi * min(t, args.steps) / args.steps))  # noqa: E731
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.aq_opt, [cosine, lambda t: 1.0])
        self.losses = (self.value_losses, self.policy_and_q_losses)

    def twin_q(self, params, obs, act):
        x = torch.cat([obs, act], -1).repeat_interleave(2, dim=0)
        return self.q_fn(params, x).squeeze(-1).unflatten(0, (-1, 2))

    def value_losses(self, obs, act):
        with torch.no_grad():
            q = self.twin_q(self.q_t, obs, act).min(-2).values
        v_pred = self.v_fn(self.v, obs).squeeze(-1)
        return q, iql.expectile_loss(q - v_pred, self.args.expectile)

    def policy_and_q_losses(self, obs, act, reward, mask, next_obs, q):
        args = self.args
        with torch.no_grad():
            v, next_v = self.v_fn(self.v, torch.cat([obs, next_obs], -2)).squeeze(-1).chunk(2, -1)
        weights = iql.awr_weights(q - v, args.temperature)
        target = iql.td_target(reward, mask, next_v, args.gamma)
        mean = torch.tanh(self.pi_fn(self.pi, obs))
        log_std = self.log_std.clamp(iql.LOG_STD_MIN, iql.LOG_STD_MAX)
        a_loss = iql.actor_loss(weights, iql.gaussian_log_prob(act, mean, log_std))
        return a_loss, iql.critic_loss(self.twin_q(self.q, obs, act), target)

    def compile(self) -> FuncIQL:
        self.losses = tuple(torch.compile(f) for f in self.losses)
        return self

    def update(self, batch: torch.Tensor) -> dict:
        obs, act, reward, mask, next_obs = offline_data.split_batch(batch, self.d, self.a)
        value_fn, policy_and_q_fn = self.losses
        q, v_loss = value_fn(obs, act)
        iql.optimizer_step(self.v_opt, v_loss.sum())
        a_loss, q_loss = policy_and_q_fn(obs, act, reward, mask, next_obs, q)
        iql.optimizer_step(self.aq_opt, (a_loss + q_loss).sum())
        self.scheduler.step()
        with torch.no_grad():
            for k, t in self.q_t.items():
                t.lerp_(self.q[k], self.args.tau)
        return {"value_loss": v_loss.detach(), "actor_loss": a_loss.detach(),
                "critic_loss": q_loss.detach()}  # fmt: skip


def func_comparison(cfg: Config) -> dict:
    """Median ms per seed-update of iql_stacked.py's update (EnsembleMLP) and FuncIQL at S = 1, S =
    cfg.seeds, eager and (cfg.compile) compiled, interleaved in rounds on the same batches."""
    torch.set_num_threads(cfg.threads)
    d, a, b, h = cfg.obs_dim, cfg.act_dim, cfg.batch_size, (cfg.hidden, cfg.hidden)
    args = iql.resolve(iql.Args(env="hopper-medium-v2", hidden_dims=h))
    packed = torch.randn(cfg.n_transitions, 2 * d + a + 2)
    packed[:, d + a + 1] = (torch.rand(cfg.n_transitions) > 0.01).float()
    gen = torch.Generator().manual_seed(0)
    fns, per = {}, {}
    for S in sorted({1, cfg.seeds}):
        idx = [torch.randint(cfg.n_transitions, (S, b), generator=gen)
               for _ in range(cfg.updates_per_round)]  # fmt: skip
        for compiled in (False, True) if cfg.compile else (False,):
            tag = f"S{S}{'_compiled' if compiled else ''}"
            ours = iql_stacked.make_agent(d, a, iql_stacked.Args(**dataclasses.asdict(args)),
                                          tuple(range(S)))  # fmt: skip
            losses = iql_stacked.loss_functions(compiled)
            func = FuncIQL(d, a, h, S, args)
            func = func.compile() if compiled else func
            fns[f"ensemble_{tag}"] = lambda o=ours, lf=losses, ix=idx: [
                iql.update(o, packed[i], args, lf) for i in ix]  # fmt: skip
            fns[f"func_{tag}"] = lambda f=func, ix=idx: [f.update(packed[i]) for i in ix]
            per[f"ensemble_{tag}"] = per[f"func_{tag}"] = S * cfg.updates_per_round
    times = {k: [] for k in fns}
    for fn in fns.values():  # warm-up (and compilation)
        fn()
    for _ in range(cfg.rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / per[name] * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    for k in fns:
        print(f"{k:>22}: median {med[k]:6.2f} ms per seed-update (min {min(times[k]):6.2f})")
    for k in (k for k in fns if k.startswith("func_")):
        ens = k.replace("func_", "ensemble_")
        print(f"{k:>22}: {med[k] / med[ens]:.3f}x the EnsembleMLP's time")
    return {"median_ms": med}


if __name__ == "__main__":
    config = tyro.cli(Config)
    print(bk.machine_line())
    func_comparison(config) if config.func else main(config)
