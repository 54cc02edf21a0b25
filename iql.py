"""Implicit Q-Learning (IQL) on D4RL-style datasets relabeled by an IRL reward from otirl_min.

The paper's IQL (Dong, Omori & Ross 2025, §5.1, Table 3) is OTR's IQL code (Luo et al. 2023, a port
of Kostrikov et al. 2021): (256, 256) ReLU MLPs with orthogonal init, a Gaussian policy with tanh
mean and state-independent log-std, the expectile value loss, AWR policy extraction and twin Q
critics regressed onto r + γ·mask·V(s'); the paper adds state normalization on MuJoCo and Adroit.

One seed, one run folder, as CORL's file. Reading order: Args, the data (load, label, buffer), the
networks (plain nn.Sequential MLPs on (B, ·) tensors), the losses, `update` (one IQL step), the
training loop, then the flags' presets and checks. Outputs in <out>/<env>__iql__<reward>__<seed>/:
TensorBoard events, summary.json and checkpoint.pt (--resume ends bitwise equal to an
uninterrupted run). iql_stacked.py is the speed variant: many seeds in one process (--seeds) on
ensemble networks, and --compile; it imports Args, the losses and `update` from here.

DEVIATION: update order as OTR / original IQL: V on min(Q_target) → actor with the *new* V → Q
onto r + γ·mask·V_new(s') → Polyak on Q_target. CORL (algorithms/offline/iql.py) updates V, then
Q with V(s') from *before* the V step, then the actor with the old advantage; it also uses
PyTorch's default init, log-std in [−20, 2] and per-dataset configs.

Example: python iql.py --env hopper-medium-replay-local --reward segMatch --seed 0
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import tyro

import bookkeeping as bk
import offline_data
import otirl_min
from otirl_min import REWARDS

ALGO = "iql"
SCRIPT = "iql.py"  # summary.json's "script": the file that made the run (iql_stacked.py's own)
EXP_ADV_MAX = 100.0  # PAPER: advantage weights exp(β·adv) are clipped at 100
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # DEVIATION: OTR's policy clamp (CORL uses -20)


@dataclass
class Args(offline_data.OfflineFlags, bk.RunFlags):
    # Inherited: --env, --dataset, --reward, --seed, --steps, --eval-* (offline_data.OfflineFlags)
    # and --out, --resume, --overwrite, --device, --threads, --track, ... (bookkeeping.RunFlags)
    # Algorithm (PAPER: Table 3 / OTR's IQL); None = the domain preset
    temperature: float | None = None  # inverse temperature β of the AWR weights exp(β·adv)
    expectile: float | None = None  # expectile τ of the value loss, in (0, 1)
    actor_dropout: float = 0.0  # dropout after the actor's hidden layers (training only)
    normalize_states: bool | None = None  # obs ← (obs − mean) / (std + 1e-3), also in evaluation
    batch_size: int = 256  # transitions per update
    hidden_dims: tuple[int, ...] = (256, 256)  # hidden layers of V, Q1, Q2 and the actor
    gamma: float = 0.99  # discount, in [0, 1)
    tau: float = 5e-3  # Polyak rate of the Q target, in (0, 1]
    actor_lr: float = 3e-4  # policy learning rate, cosine-decayed to 0 over --steps
    critic_lr: float = 3e-4  # Q learning rate (constant)
    value_lr: float = 3e-4  # V learning rate (constant)
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16: autocast matmuls (evidence: docs/iql.md)


# ===== Data: the dataset, labeled by the IRL reward =====
def load_buffer(args: Args, info: offline_data.DatasetInfo, ckpts: list | None = None):
    """PAPER: §5.1, the dataset with its rewards replaced by --reward's labels (on resume: the
    rewards the checkpoints trained on), as rows [obs, act, reward, mask, next_obs]."""
    with bk.data_errors((ValueError, FileNotFoundError)):  # a bad file is one line
        data = offline_data.load_dataset(args.env, args.dataset)
        # DEVIATION: OTR clips only the critic's input actions to [-1, 1]; we clip once for both
        # (a no-op on D4RL and our SAC-generated data, whose actions lie in [-1, 1]).
        data["actions"] = np.clip(data["actions"], -1.0, 1.0)
        if ckpts is None:
            rewards, label_info = otirl_min.relabel(data, args.reward, info.domain, args.n_experts,
                                                    args.metric, name=info.name,
                                                    start_xy=info.start_xy)  # fmt: skip
        else:
            rewards, label_info = offline_data.saved_rewards(ckpts[0], data), None
    buffer = offline_data.pack_buffer(data, rewards, label_info, args.normalize_states, args.device)
    for ckpt in ckpts or []:  # resume on the data the checkpoints were trained on only
        bk.check_data_hash(ckpt, buffer.data_hash, "the checkpoint")
    return buffer


# ===== Networks: plain MLPs on (B, ·) tensors =====
def orthogonal_(layer: nn.Linear, gain: float = math.sqrt(2)) -> nn.Linear:
    # PAPER: orthogonal init; OTR uses gain √2 on every layer, output layers included, zero bias.
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...], dropout: float = 0.0) -> nn.Sequential:
    """Linear-ReLU layers (each ReLU followed by dropout when `dropout` > 0), then a Linear."""
    layers, d = [], in_dim
    for h in hidden:
        layers += [orthogonal_(nn.Linear(d, h)), nn.ReLU()]
        layers += [nn.Dropout(dropout)] if dropout > 0 else []
        d = h
    return nn.Sequential(*layers, orthogonal_(nn.Linear(d, out_dim)))


class TwinQ(nn.Module):
    """The twin critics Q1, Q2: (obs, act) of shape (B, ·) -> (2, B), float32 also under bf16."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1, hidden), mlp(obs_dim + act_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1)
        return torch.stack([self.q1(x), self.q2(x)]).squeeze(-1).float()


class GaussianPolicy(nn.Module):
    """PAPER: §5.1, OTR's policy N(tanh(MLP(s)), exp(log_std)²), state-independent log-std 0."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], dropout: float):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden, dropout)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, d) -> mean (B, a), log-std (a,)."""
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return torch.tanh(self.net(obs)).float(), log_std

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
        """Deterministic (mode) action for evaluation, on normalized observations."""
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None])[0][0].clamp(-1.0, 1.0).cpu().numpy()


def networks(obs_dim: int, act_dim: int, args: Args) -> tuple[nn.Module, GaussianPolicy, TwinQ]:
    """V, the actor and the twin critics, drawn in this order under torch.manual_seed(--seed):
    iql_stacked.py builds each stacked seed with this function, so that seed k of a stacked run
    starts with exactly the weights of `iql.py --seed k`."""
    torch.manual_seed(args.seed)
    h = args.hidden_dims
    vf = mlp(obs_dim, 1, h)
    actor = GaussianPolicy(obs_dim, act_dim, h, args.actor_dropout)
    qf = TwinQ(obs_dim, act_dim, h)
    return vf, actor, qf


# ===== Losses (pure; means over the batch, the last axis: also per seed in iql_stacked.py) =====
def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """PAPER: mean of |τ − 1(u ≤ 0)|·u², u = Q − V (weight τ if u > 0, else 1 − τ, as OTR)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.square()).mean(-1)


def awr_weights(adv: torch.Tensor, temperature: float) -> torch.Tensor:
    return torch.exp(adv * temperature).clamp(max=EXP_ADV_MAX)


def td_target(reward, mask, next_v, gamma: float) -> torch.Tensor:
    return reward + gamma * mask * next_v


def gaussian_log_prob(act, mean, log_std) -> torch.Tensor:
    z = (act - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def actor_loss(weights: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    return -(weights * log_prob).mean(-1)


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The sum of the two critics' MSEs, as OTR (CORL averages them); q (..., 2, B), target
    (..., B)."""
    return (q - target.unsqueeze(-2)).square().mean(-1).sum(-1)


# ===== Agent and update =====
@dataclass
class Agent:
    vf: nn.Module
    actor: nn.Module
    qf: nn.Module
    q_target: nn.Module
    v_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    q_opt: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR  # the actor's cosine learning rate
    obs_dim: int
    act_dim: int

    STATE = ("vf", "actor", "qf", "q_target", "v_opt", "actor_opt", "q_opt", "scheduler")


def make_agent(obs_dim: int, act_dim: int, args: Args, nets: tuple | None = None) -> Agent:
    """The networks (`nets`, default this seed's: `networks`), their Q target and optimizers
    (CORL's three Adams), on the device."""
    vf, actor, qf = (net.to(args.device) for net in nets or networks(obs_dim, act_dim, args))
    q_target = copy.deepcopy(qf).requires_grad_(False)
    fused = {"fused": True} if args.device.split(":")[0] in ("cpu", "cuda") else {}
    v_opt = torch.optim.Adam(vf.parameters(), lr=args.value_lr, **fused)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **fused)
    q_opt = torch.optim.Adam(qf.parameters(), lr=args.critic_lr, **fused)

    def cosine(t: int) -> float:  # PAPER: cosine decay to 0 on the policy only (as OTR)
        return 0.5 * (1 + math.cos(math.pi * min(t, args.steps) / args.steps))

    scheduler = torch.optim.lr_scheduler.LambdaLR(actor_opt, cosine)
    return Agent(vf, actor, qf, q_target, v_opt, actor_opt, q_opt, scheduler, obs_dim, act_dim)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ' ← (1 − τ)·θ' + τ·θ."""
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


def autocast(args: Args):
    """--precision bf16: the matmuls in bfloat16 (native on AMX / AVX512-BF16 CPUs), with float32
    master weights, outputs, losses and Adam; fp32: a no-op context."""
    bf16 = args.precision == "bf16"
    return torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=bf16)


def value_losses(agent: Agent, obs, act, args: Args):
    """The V step's loss: expectile regression of V(s) onto min_i Q_target_i(s, a)."""
    with torch.no_grad(), autocast(args):
        q = agent.q_target(obs, act).min(-2).values  # (B,)
    with autocast(args):
        v_pred = agent.vf(obs).squeeze(-1).float()  # float32 also under --precision bf16
    return q, expectile_loss(q - v_pred, args.expectile)


def policy_and_q_losses(agent: Agent, obs, act, reward, mask, next_obs, q, args: Args):
    """The actor's AWR loss and the critics' TD loss, both with the freshly updated V."""
    with torch.no_grad(), autocast(args):
        v, next_v = agent.vf(obs).squeeze(-1).float(), agent.vf(next_obs).squeeze(-1).float()
    weights = awr_weights(q - v, args.temperature)
    target = td_target(reward, mask, next_v, args.gamma)
    with autocast(args):
        policy, q_pred = agent.actor(obs), agent.qf(obs, act)
    return actor_loss(weights, gaussian_log_prob(act, *policy)), critic_loss(q_pred, target), v


def update(agent: Agent, batch: torch.Tensor, args: Args,
           losses=(value_losses, policy_and_q_losses)) -> dict:  # fmt: skip
    """One IQL step in OTR's order (V, actor, Q, Polyak) on a batch of rows (B, row): the
    detached losses, no host sync. (iql_stacked.py: batches (S, B, row) of S seeds, per-seed
    losses (S,) summed for the backward, its `losses` maybe compiled.)"""
    obs, act, reward, mask, next_obs = offline_data.split_batch(batch, agent.obs_dim, agent.act_dim)
    value_fn, policy_and_q_fn = losses
    q, v_loss = value_fn(agent, obs, act, args)
    optimizer_step(agent.v_opt, v_loss.sum())
    a_loss, q_loss, v = policy_and_q_fn(agent, obs, act, reward, mask, next_obs, q, args)
    # One backward for both (disjoint parameters: the same gradients as two; under --compile
    # the two losses come out of one graph), then the actor's and the critics' Adam steps.
    agent.actor_opt.zero_grad(set_to_none=True)
    agent.q_opt.zero_grad(set_to_none=True)
    (a_loss + q_loss).sum().backward()
    agent.actor_opt.step()
    agent.q_opt.step()
    agent.scheduler.step()
    polyak_update(agent.q_target, agent.qf, args.tau)
    losses = {"value_loss": v_loss, "actor_loss": a_loss, "critic_loss": q_loss}
    return {**{k: v.detach() for k, v in losses.items()}, "advantage": (q - v).mean(-1)}


# ===== Training: one seed, one run folder =====
def summary(args: Args, progress: dict, script: str = SCRIPT) -> dict:
    """summary.json: scores per evaluation, avg4, times, first losses, labeling statistics."""
    p, scores = progress, progress["history"]
    return bk.summary(
        args, algo=ALGO, env=args.env, reward=args.reward, seed=args.seed, steps=p["step"],
        total_steps=args.steps, scores=scores,
        normalized_score_last=scores[-1]["normalized_score"] if scores else None,
        labeling_seconds=p["labeling_seconds"], **bk.run_times(p),
        label_info=json.loads(p["label_info"]), script=script,
    )  # fmt: skip


def checkpoint_state(agent: Agent, buffer: offline_data.Buffer, gen, progress, args) -> dict:
    """What checkpoint.pt holds: the networks, optimizers, RNGs, progress, rewards trained on."""
    state = {name: getattr(agent, name).state_dict() for name in Agent.STATE}
    state |= dict(rng=bk.rng_state(args.device, gen), progress=progress)
    return state | dict(rewards=buffer.rewards, data_hash=buffer.data_hash)


@torch.no_grad()
def evaluate(agent: Agent, buffer, info, env, step: int, args: Args) -> tuple[float, float]:
    """PAPER: the deterministic policy's D4RL normalized score (and return) over --eval-episodes."""
    policy = functools.partial(agent.actor.act, mean=buffer.obs_mean, std=buffer.obs_std)
    agent.actor.eval()
    score, ret = offline_data.evaluate_score(info, env, policy, args.eval_episodes,
                                             (args.seed, step), args.eval_max_steps)  # fmt: skip
    agent.actor.train()
    return score, ret


def check_networks(ckpt: dict, vf: nn.Module, folder: Path, other: str) -> None:
    """Refuse (one line) a checkpoint of the other file's networks (ensembles or plain MLPs)."""
    if set(ckpt["vf"]) != set(vf.state_dict()):
        raise bk.UsageError(f"--resume: {folder / bk.CHECKPOINT} holds {other}'s networks: "
                            f"resume it with {other}")  # fmt: skip


def main(args: Args) -> dict:
    """Train IQL as configured by `args`; return the summary, also written to summary.json."""
    started, args = time.perf_counter(), resolve(args)
    bk.setup_device(args, args.deterministic)
    info = offline_data.dataset_info(args.env)
    folder = bk.run_folder(args.out, args.env, ALGO, args.reward, args.seed)
    ckpt = bk.claim_and_resume(folder, args, UNCHECKED, SCRIPT)
    bk.seed_everything(args.seed)
    buffer = load_buffer(args, info, None if ckpt is None else [ckpt])
    agent = make_agent(info.obs_dim, info.act_dim, args)
    gen = torch.Generator(device=args.device).manual_seed(args.seed)  # the batch sampler
    if ckpt is None:
        bk.seed_everything(args.seed)  # dropout draws from here
        progress = bk.new_progress(
            labeling_seconds=buffer.label_info["labeling_seconds"],
            label_info=json.dumps(buffer.label_info, default=bk.jsonable),
        )
    else:
        check_networks(ckpt, agent.vf, folder, "iql_stacked.py")
        for name in Agent.STATE:
            getattr(agent, name).load_state_dict(ckpt[name])
        bk.set_rng_state(ckpt["rng"], args.device, gen)
        progress = ckpt["progress"]
    done = bk.finished_summary(folder, progress["step"], args.steps)
    if done is not None:  # --resume of a finished run: its summary is read, nothing written
        return done
    start, wall_before = progress["step"], progress["wall_seconds"]
    env, writer = offline_data.make_env(info, seed=args.seed), bk.open_writer(folder, args, start)
    bar = bk.progress_bar(args.steps, start, f"{args.env} {args.reward} seed {args.seed}")
    t0, n0, sps = time.perf_counter(), start, 0.0
    with bar:  # closed (its line ended) also when a check stops the run
        for step in range(start + 1, args.steps + 1):
            idx = torch.randint(len(buffer.rows), (args.batch_size,), generator=gen,
                                device=buffer.rows.device)  # fmt: skip
            losses = update(agent, buffer.rows[idx], args)
            if step == 1:  # kept in summary.json: same seed -> same first losses
                progress["first_losses"] = {name: v.item() for name, v in losses.items()}
            if step % args.log_every == 0 or step == args.steps:
                bk.check_finite(losses, step)
                sps = (step - n0) / (time.perf_counter() - t0)
                lr = agent.scheduler.get_last_lr()[0]
                bk.log_scalars(writer, step, losses, actor_lr=lr, SPS=sps)
                bar.update(step - bar.n)
                bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
            if step % args.eval_every == 0 or step == args.steps:
                t_eval = time.perf_counter()
                score, ret = evaluate(agent, buffer, info, env, step, args)
                progress["history"].append({"step": step, "normalized_score": score, "return": ret})
                bk.log_scalars(writer, step, {}, normalized_score=score, episodic_return=ret)
                progress["step"] = step
                progress["train_seconds"] += t_eval - t0
                progress["eval_seconds"] += time.perf_counter() - t_eval
                progress["wall_seconds"] = wall_before + time.perf_counter() - started
                state = checkpoint_state(agent, buffer, gen, progress, args)
                bk.save_checkpoint(folder, state, args)
                bk.write_summary(folder, summary(args, progress))
                bar.set_postfix(SPS=f"{sps:.0f}", score=f"{score:.1f}")
                t0, n0 = time.perf_counter(), step
    bk.close_writer(writer, args)
    env.close()
    if start == args.steps:  # a run resumed at its end whose summary.json was lost
        bk.write_summary(folder, summary(args, progress))
    return summary(args, progress)


def cli() -> None:
    with bk.one_line_errors(SCRIPT):
        result = main(tyro.cli(Args))
    keys = ("env", "reward", "seed", "steps", "normalized_score_avg4")
    print(json.dumps({k: result[k] for k in keys}))


# ===== Flags: the presets and the checks =====
# PAPER: Table 3, per domain (the rest is shared: the Args defaults). Table 3 says "Dropout: None"
# for every domain although OTR's Adroit config (kept by the paper, it says) has actor dropout 0.1:
# we follow Table 3 (`--actor-dropout 0.1` is OTR's Adroit setting).
# PAPER: §5.1, state normalization on for MuJoCo and Adroit, the one change to OTR's IQL.
PRESETS = {
    "mujoco": dict(temperature=3.0, expectile=0.7, normalize_states=True, eval_every=10_000),
    "adroit": dict(temperature=0.5, expectile=0.7, normalize_states=True, eval_every=10_000),
    "antmaze": dict(temperature=10.0, expectile=0.9, normalize_states=False, eval_every=50_000),
}
EVAL_EPISODES = {"mujoco": 10, "adroit": 10, "antmaze": 100}  # PAPER: AntMaze 100 episodes
CHECKS = {
    **bk.RUN_CHECKS,
    **dict.fromkeys([*offline_data.COUNT_FLAGS, "batch_size"], bk.AT_LEAST_1),
    "seed": bk.SEED,
    **dict.fromkeys(["actor_lr", "critic_lr", "value_lr"], bk.POSITIVE),
    "hidden_dims": ("one or more sizes >= 1", lambda v: len(v) > 0 and min(v) >= 1),
    "expectile": ("in (0, 1)", lambda v: 0 < v < 1),
    "gamma": ("in [0, 1)", lambda v: 0 <= v < 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
    "actor_dropout": ("in [0, 1)", lambda v: 0 <= v < 1),
    "temperature": (">= 0 and finite", lambda v: 0 <= v < math.inf),
}
UNCHECKED = {"dataset"}  # with bookkeeping's: resuming may change these


def algo_name(args: Args) -> str:
    return ALGO


def resolve(args: Args) -> Args:
    """Fill every None hyperparameter from the preset of the dataset's domain, then check all."""
    bk.check_choice("reward", args.reward, REWARDS)
    with bk.data_errors():  # an unknown dataset id
        info = offline_data.dataset_info(args.env)
    preset = {**PRESETS[info.domain], "eval_episodes": EVAL_EPISODES[info.domain]}
    filled = {k: v for k, v in preset.items() if getattr(args, k) is None}
    args = dataclasses.replace(args, **filled)
    bk.check_flags(args, CHECKS)
    bk.check_tracking(args)
    return args


if __name__ == "__main__":
    cli()
