"""Implicit Q-Learning (IQL) on D4RL-style datasets relabeled by an IRL reward from otirl_min.

The paper's IQL (Dong, Omori & Ross 2025, §5.1, Table 3) is OTR's IQL code (Luo et al. 2023, a port
of Kostrikov et al. 2021): (256, 256) ReLU MLPs with orthogonal init, a Gaussian policy with tanh
mean and state-independent log-std, the expectile value loss, AWR policy extraction and twin Q
critics regressed onto r + γ·mask·V(s'); the paper adds state normalization on MuJoCo and Adroit.

Reading order: Args, the data (load, label, buffer), the networks, the losses, `update` (one IQL
step), the training loop, then the flags' presets and checks. Stacked seeds (`--seeds s_1 .. s_S`:
S runs in one process, each writing its own run folder) and `--compile` are speed machinery, at
the end of the file. Outputs in <out>/<env>__iql__<reward>__<seed>/: TensorBoard events,
summary.json and checkpoint.pt (--resume ends bitwise equal to an uninterrupted run).

DEVIATION: update order as OTR / original IQL: V on min(Q_target) → actor with the *new* V → Q
onto r + γ·mask·V_new(s') → Polyak on Q_target. CORL (algorithms/offline/iql.py) updates V, then
Q with V(s') from *before* the V step, then the actor with the old advantage; it also uses
PyTorch's default init, log-std in [−20, 2] and per-dataset configs.

Example: python iql.py --env hopper-medium-replay-local --reward segMatch --seed 0
"""

from __future__ import annotations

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
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import bookkeeping as bk
import offline_data
import otirl_min
from otirl_min import REWARDS

ALGO = "iql"
EXP_ADV_MAX = 100.0  # PAPER: advantage weights exp(β·adv) are clipped at 100
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # DEVIATION: OTR's policy clamp (CORL uses -20)


@dataclass
class Args(offline_data.OfflineFlags, bk.RunFlags):
    # Inherited: --env, --dataset, --reward, --seed, --steps, --eval-* (offline_data.OfflineFlags)
    # and --out, --resume, --overwrite, --device, --threads, --track, ... (bookkeeping.RunFlags)
    seeds: tuple[int, ...] | None = None  # train these seeds stacked in one process (--seed unused)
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
    compile: bool = False  # torch.compile the loss computations (needs a C++ compiler; ~1 min)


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


# ===== Networks =====
# Every network is an ensemble with a leading member axis (EnsembleMLP, at the end of the file):
# the twin critics are 2 members, V and the actor 1; with --seeds, S stacked seeds are S times as
# many. Member k starts exactly as `mlp(...)` would.
def orthogonal_(layer: nn.Linear, gain: float = math.sqrt(2)) -> nn.Linear:
    # PAPER: orthogonal init; OTR uses gain √2 on every layer, output layers included, zero bias.
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [orthogonal_(nn.Linear(d, h)), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, orthogonal_(nn.Linear(d, out_dim)))


class TwinQ(nn.Module):
    """Twin Q per seed: (obs, act) of shape (S, B, ·) -> (S, 2, B)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], n_seeds: int = 1):
        super().__init__()
        self.net = EnsembleMLP(obs_dim + act_dim, 1, hidden, n=2 * n_seeds)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1).repeat_interleave(2, dim=0)  # seed-major: s1q1, s1q2, ..
        return self.net(x).squeeze(-1).unflatten(0, (-1, 2))


class GaussianPolicy(nn.Module):
    """PAPER: §5.1, OTR's policy N(tanh(MLP(s)), exp(log_std)²), state-independent log-std 0."""

    def __init__(self, obs_dim, act_dim, hidden: tuple[int, ...], dropout: float, n_seeds=1):
        super().__init__()
        self.net = EnsembleMLP(obs_dim, act_dim, hidden, n=n_seeds, dropout=dropout)
        self.log_std = nn.Parameter(torch.zeros(n_seeds, 1, act_dim))

    def forward(self, obs: torch.Tensor, members: slice | None = None):
        """obs (S, B, d) -> mean (S, B, a), log-std (S, 1, a); `members`: some seeds only."""
        log_std = self.log_std if members is None else self.log_std[members]
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return torch.tanh(self.net(obs, members)), log_std

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor, k: int = 0) -> np.ndarray:
        """Deterministic (mode) action of seed k for evaluation, on normalized observations."""
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None, None], slice(k, k + 1))[0][0, 0].clamp(-1.0, 1.0).cpu().numpy()


# ===== Losses (pure; one value per seed: means over the batch, the last axis) =====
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
    vf: EnsembleMLP
    actor: GaussianPolicy
    qf: TwinQ
    q_target: TwinQ
    v_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    q_opt: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR  # the actor's cosine learning rate
    obs_dim: int
    act_dim: int

    STATE = ("vf", "actor", "qf", "q_target", "v_opt", "actor_opt", "q_opt", "scheduler")


def make_agent(obs_dim: int, act_dim: int, args: Args, seeds: tuple[int, ...] = (0,)) -> Agent:
    """Networks and optimizers (CORL's three Adams) of S = len(seeds) stacked seeds, S = 1 without
    --seeds; seed k's networks start exactly as in a single-seed run of that seed."""
    vf, actor, qf = seeded_networks(obs_dim, act_dim, args, seeds)  # (stacked seeds: at the end)
    q_target = TwinQ(obs_dim, act_dim, args.hidden_dims, len(seeds)).to(args.device)
    q_target.requires_grad_(False).load_state_dict(qf.state_dict())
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


def value_losses(agent: Agent, obs, act, args: Args):
    """The V step's loss: expectile regression of V(s) onto min_i Q_target_i(s, a)."""
    with torch.no_grad(), bk.autocast(args.device, args.precision):
        q = agent.q_target(obs, act).min(-2).values  # (S, B)
    with bk.autocast(args.device, args.precision):
        v_pred = agent.vf(obs).squeeze(-1)
    return q, expectile_loss(q - v_pred, args.expectile)


def policy_and_q_losses(agent: Agent, obs, act, reward, mask, next_obs, q, args: Args):
    """The actor's AWR loss and the critics' TD loss, both with the freshly updated V."""
    with torch.no_grad(), bk.autocast(args.device, args.precision):
        v, next_v = agent.vf(obs).squeeze(-1), agent.vf(next_obs).squeeze(-1)
    weights = awr_weights(q - v, args.temperature)
    target = td_target(reward, mask, next_v, args.gamma)
    with bk.autocast(args.device, args.precision):
        policy, q_pred = agent.actor(obs), agent.qf(obs, act)
    return actor_loss(weights, gaussian_log_prob(act, *policy)), critic_loss(q_pred, target), v


def update(agent: Agent, batch: torch.Tensor, args: Args) -> dict:
    """One IQL step in OTR's order (V, actor, Q, Polyak) on each seed's own batch (S, B, row):
    detached per-seed losses (S,), no host sync. The seeds share no parameter, so summing their
    losses leaves each seed's gradients its own."""
    obs, act, reward, mask, next_obs = offline_data.split_batch(batch, agent.obs_dim, agent.act_dim)
    value_fn, policy_and_q_fn = loss_functions(args.compile)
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


# ===== Training =====
@dataclass
class SeedRun:
    """What one seed writes in its run folder (S of them with --seeds, one without)."""

    args: Args  # the run's flags, with this seed
    folder: Path  # <out>/<env>__iql__<reward>__<seed>/
    gen: torch.Generator  # its batch sampler
    env: object  # its gymnasium evaluation env
    writer: SummaryWriter
    progress: dict  # step, evaluations, timings: saved in its checkpoint


@dataclass
class Run:
    args: Args
    info: offline_data.DatasetInfo
    agent: Agent
    buffer: offline_data.Buffer
    seeds: list[SeedRun]
    started: float  # time.perf_counter() when this process started the run


def summary(s: SeedRun) -> dict:
    """summary.json: scores per evaluation, avg4, times, first losses, labeling statistics."""
    a, p = s.args, s.progress
    scores = p["history"]
    return bk.summary(
        a, algo=ALGO, env=a.env, reward=a.reward, seed=a.seed, steps=p["step"],
        total_steps=a.steps, scores=scores,
        normalized_score_last=scores[-1]["normalized_score"] if scores else None,
        labeling_seconds=p["labeling_seconds"], **bk.run_times(p),
        label_info=json.loads(p["label_info"]),
    )  # fmt: skip


def save(run: Run) -> list[dict]:
    """Each seed's checkpoint (its networks, optimizers, RNGs, progress and the rewards trained
    on) and summary.json, atomically; returns the summaries."""
    nets, S = {name: getattr(run.agent, name).state_dict() for name in Agent.STATE}, len(run.seeds)
    summaries = []
    for k, s in enumerate(run.seeds):
        p = s.progress
        p["wall_seconds"] = p["wall_before"] + time.perf_counter() - run.started
        state = seed_slice(nets, k, S) | dict(rng=bk.rng_state(s.args.device, s.gen), progress=p)
        state |= dict(rewards=run.buffer.rewards, data_hash=run.buffer.data_hash)
        bk.save_checkpoint(s.folder, state, s.args, keep_previous=S > 1)
        summaries.append(summary(s))
        bk.write_summary(s.folder, summaries[-1])
    return summaries


@torch.no_grad()
def evaluate_and_save(run: Run, step: int, train_seconds: float) -> list[float]:
    """Each seed's deterministic policy over --eval-episodes in its own env (PAPER: D4RL normalized
    score), then the checkpoints; returns the scores."""
    t_eval, actor, b, scores = time.perf_counter(), run.agent.actor.eval(), run.buffer, []
    for k, s in enumerate(run.seeds):
        a = s.args
        policy = functools.partial(actor.act, mean=b.obs_mean, std=b.obs_std, k=k)
        score, ret = offline_data.evaluate_score(run.info, s.env, policy, a.eval_episodes,
                                                 (a.seed, step), a.eval_max_steps)  # fmt: skip
        s.progress["history"].append({"step": step, "normalized_score": score, "return": ret})
        bk.log_scalars(s.writer, step, {}, normalized_score=score, episodic_return=ret)
        scores.append(score)
    actor.train()
    for s in run.seeds:
        s.progress["step"] = step
        s.progress["train_seconds"] += train_seconds
        s.progress["eval_seconds"] += time.perf_counter() - t_eval
    save(run)
    return scores


def train(run: Run) -> None:
    args, start = run.args, run.seeds[0].progress["step"]
    seeds = ",".join(str(s.args.seed) for s in run.seeds)
    bar = bk.progress_bar(args.steps, start, f"{args.env} {args.reward} seed {seeds}")
    t0, n0, sps = time.perf_counter(), start, 0.0
    with bar:  # closed (its line ended) also when a check stops the run
        for step in range(start + 1, args.steps + 1):
            losses = update(run.agent, sample_batch(run), args)
            if step == 1:  # kept in summary.json: same seed -> same first losses
                for k, s in enumerate(run.seeds):
                    s.progress["first_losses"] = {name: v[k].item() for name, v in losses.items()}
            if step % args.log_every == 0 or step == args.steps:
                bk.check_finite(losses, step)
                sps = (step - n0) / (time.perf_counter() - t0)
                lr = run.agent.scheduler.get_last_lr()[0]
                for k, s in enumerate(run.seeds):
                    seed_losses = {name: v[k] for name, v in losses.items()}
                    bk.log_scalars(s.writer, step, seed_losses, actor_lr=lr, SPS=sps)
                bar.update(step - bar.n)
                bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
            if step % args.eval_every == 0 or step == args.steps:
                scores = evaluate_and_save(run, step, time.perf_counter() - t0)
                bar.set_postfix(SPS=f"{sps:.0f}", score=" ".join(f"{x:.1f}" for x in scores))
                t0, n0 = time.perf_counter(), step


def sample_batch(run: Run) -> torch.Tensor:
    """(S, B, row): each seed's own batch, drawn with its own sampler."""
    rows, b = run.buffer.rows, run.args.batch_size
    idx = [torch.randint(len(rows), (b,), generator=s.gen, device=rows.device) for s in run.seeds]
    return rows[torch.stack(idx)]


def start_run(args: Args) -> Run:
    """Resolve flags, claim each seed's run folder, load (or resume) everything, open outputs."""
    started, args = time.perf_counter(), resolve(args)
    bk.setup_device(args, args.deterministic)
    info = offline_data.dataset_info(args.env)
    per_seed = [dataclasses.replace(args, seed=s, seeds=None) for s in args.seeds or (args.seed,)]
    folders = [bk.run_folder(a.out, a.env, ALGO, a.reward, a.seed) for a in per_seed]
    ckpts = bk.claim_and_resume_seeds(folders, per_seed, UNCHECKED, "iql.py")
    seeds = tuple(a.seed for a in per_seed)
    bk.seed_everything(seeds[0])
    buffer = load_buffer(args, info, ckpts)
    agent = make_agent(info.obs_dim, info.act_dim, args, seeds)
    gens = [torch.Generator(device=args.device).manual_seed(s) for s in seeds]
    if ckpts is None:
        bk.seed_everything(seeds[0])  # dropout draws from here, as in a single-seed run
        labeled = dict(
            labeling_seconds=buffer.label_info["labeling_seconds"],
            label_info=json.dumps(buffer.label_info, default=bk.jsonable),
        )
        progress = [bk.new_progress(**labeled) for _ in seeds]
    else:
        for name in Agent.STATE:
            getattr(agent, name).load_state_dict(seed_stack([c[name] for c in ckpts]))
        for gen, ckpt in zip(gens, ckpts, strict=True):
            bk.set_rng_state(ckpt["rng"], args.device, gen)
        progress = [c["progress"] for c in ckpts]
    outputs = []
    for a, folder, gen, p in zip(per_seed, folders, gens, progress, strict=True):
        p["wall_before"] = p["wall_seconds"]
        env, writer = offline_data.make_env(info, seed=a.seed), bk.open_writer(folder, a, p["step"])
        outputs.append(SeedRun(a, folder, gen, env, writer, p))
    return Run(args, info, agent, buffer, outputs, started)


def main(args: Args) -> dict | list[dict]:
    """Train IQL as configured by `args`; return the summary (with --seeds: one per seed), also
    written to each seed's summary.json."""
    run = start_run(args)
    finished = [bk.finished_summary(s.folder, s.progress["step"], args.steps) for s in run.seeds]
    train(run)  # --resume of a finished run: nothing to train, its summaries are read
    for s in run.seeds:
        bk.close_writer(s.writer, s.args)
        s.env.close()
    summaries = finished if None not in finished else save(run)
    return summaries if args.seeds else summaries[0]


def cli() -> None:
    with bk.one_line_errors("iql.py"):
        result = main(tyro.cli(Args))
    keys = ("env", "reward", "seed", "steps", "normalized_score_avg4")
    for summary_k in result if isinstance(result, list) else [result]:
        print(json.dumps({k: summary_k[k] for k in keys}))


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
    "seeds": (
        "one or more distinct seeds in [0, 2**32)",
        lambda v: len(v) == len(set(v)) > 0 and all(0 <= s < 2**32 for s in v),
    ),
}
UNCHECKED = {"dataset", "seeds", "compile"}  # with bookkeeping's: resuming may change these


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
    bk.check_tracking(args, runs=len(args.seeds or ()))
    return args


# ===== Stacked seeds and --compile: speed machinery (numbers in benchmarks/README.md) =====
# `--seeds s_1 .. s_S` stacks S independent runs on the networks' member axis (S members, 2S for
# the critics, seed-major): one batched matmul per layer serves every seed, and Adam, being
# elementwise, keeps the seeds independent; the seeds share no parameter, so summing their losses
# leaves each seed's gradients its own. A single seed is S = 1. torch.func's stacking of
# nn.Sequential MLPs (vmap) ran 1.3x slower eager, 2.4-2.9x compiled (benchmarks/iql_update.py).
class EnsembleMLP(nn.Module):
    """`n` independent MLPs, one batched matmul per layer: x (B, in) or (n, B, in) -> (n, B, out);
    dropout after each hidden ReLU (training only). Member k starts exactly as `mlp(...)` would."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], n: int, dropout=0.0):
        super().__init__()
        linears = lambda: [m for m in mlp(in_dim, out_dim, hidden) if isinstance(m, nn.Linear)]  # noqa: E731
        layers = list(zip(*[linears() for _ in range(n)], strict=True))  # per layer: n Linears
        self.weights = nn.ParameterList(torch.stack([m.weight.T for m in ls]) for ls in layers)
        self.biases = nn.ParameterList(torch.stack([m.bias[None] for m in ls]) for ls in layers)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        weights, biases = list(self.weights), list(self.biases)
        if members is not None:  # not in training: a sliced parameter's backward costs a pass
            weights, biases = [w[members] for w in weights], [b[members] for b in biases]
        x = x.expand(len(weights[0]), *x.shape) if x.dim() == 2 else x
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            # bmm, then the bias: --compile fuses `+ b` into the ReLU (baddbmm would copy b first);
            # in place, as bmm's backward needs only x and w; b in x's dtype under bf16 autocast
            x = torch.bmm(x, w)
            x.add_(b.to(x.dtype))
            if i < len(weights) - 1:
                x = F.dropout(x.relu_(), self.dropout, self.training)
        return x.float()  # float32 also under --precision bf16


def seeded_networks(obs_dim: int, act_dim: int, args: Args, seeds: tuple[int, ...]):
    """V, the actor and the twin critics of S = len(seeds) stacked seeds, on the device; seed k's
    members initialized under torch.manual_seed(seed), exactly as a single-seed run's."""
    h, S = args.hidden_dims, len(seeds)
    networks = lambda n: (EnsembleMLP(obs_dim, 1, h, n=n),  # noqa: E731  (V, actor, Q of n seeds)
                          GaussianPolicy(obs_dim, act_dim, h, args.actor_dropout, n),
                          TwinQ(obs_dim, act_dim, h, n))  # fmt: skip
    per_seed = []
    for seed in seeds:
        torch.manual_seed(seed)
        per_seed.append(networks(1))
    stacked = zip(networks(S), zip(*per_seed, strict=True), strict=True)
    return tuple(stack_(net, nets).to(args.device) for net, nets in stacked)


def stack_(stacked: nn.Module, per_seed: list[nn.Module]) -> nn.Module:
    """Copy S single-seed networks into the seed axis of `stacked` (seed-major members)."""
    with torch.no_grad():
        for name, p in stacked.named_parameters():
            p.copy_(torch.cat([net.get_parameter(name) for net in per_seed]))
    return stacked


def seed_slice(state, k: int, n_seeds: int):
    """Seed k's part of a stacked run's state_dict (modules, Adam, scheduler): every tensor with a
    member axis of n_seeds·m rows keeps its m rows of seed k; scalars (Adam's step) stay."""
    if isinstance(state, dict):
        return {key: seed_slice(v, k, n_seeds) for key, v in state.items()}
    if isinstance(state, torch.Tensor) and state.dim() > 0:
        m = state.shape[0] // n_seeds
        return state[k * m : (k + 1) * m].clone()
    return state


def seed_stack(states: list):
    """The inverse of seed_slice: per-seed state_dicts -> one stacked state_dict."""
    first = states[0]
    if isinstance(first, dict):
        return {key: seed_stack([s[key] for s in states]) for key in first}
    if isinstance(first, torch.Tensor) and first.dim() > 0:
        return torch.cat(states)
    return first


@functools.cache
def loss_functions(compiled: bool):
    """The two loss computations, or with --compile their torch.compile'd forms (which fuse each
    bias add with its ReLU and the losses' elementwise maths, after ~30-60 s of compiling: 1.1x
    at S = 5, docs/iql.md "Update speed"; compiling Adam and Polyak gained nothing)."""
    fns = (value_losses, policy_and_q_losses)
    return tuple(torch.compile(f) for f in fns) if compiled else fns


if __name__ == "__main__":
    cli()
