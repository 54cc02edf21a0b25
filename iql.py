"""Implicit Q-Learning (IQL) on D4RL-style datasets relabeled by an IRL reward from otirl_min.

Reproduces the IQL setup of the paper (Dong, Omori & Ross 2025, §5.1 and Table 3), which runs OTR's
IQL code (Luo et al. 2023, a port of Kostrikov et al. 2021): (256, 256) ReLU MLPs with orthogonal
init, a Gaussian policy with tanh mean and state-independent log-std, the expectile value loss, AWR
policy extraction and twin Q critics regressed onto r + γ·mask·V(s'). The paper's one change to
OTR's IQL, state normalization on MuJoCo and Adroit, is part of the domain presets below.

IMPL NOTES
- Update order as in OTR / original IQL: V on min(Q_target) → actor with the *new* V → Q onto
  r + γ·mask·V_new(s') → Polyak on Q_target. CORL (algorithms/offline/iql.py) instead updates V,
  then Q with V(s') from *before* the V step, then the actor with the old advantage; it also uses
  PyTorch default init, log-std in [−20, 2] and per-dataset configs (ALGO_FACTS §1.4).
- Speed: Adam is fused; the actor and Q steps share one backward and one optimizer call (disjoint
  parameters and losses, so this equals two separate steps); batches are gathered on-device with a
  torch.Generator; losses are read back only every --log-every steps. The twin critics are one
  ensemble ([2, in, out] weights, one batched matmul per layer): as fast as two separate MLPs
  here (2.0-2.2 ms fwd+bwd either way at batch 256), and it stacks further (e.g. seeds).
  See benchmarks/iql_update.py for measurements.

Outputs in <out>/<env>__iql__<reward>__<seed>/: TensorBoard events, summary.json (scores per
evaluation, avg4 = mean of the last four, timings) and checkpoint.pt (overwritten at every
evaluation; --resume continues from it and ends bitwise equal to an uninterrupted run).

Example: python iql.py --env hopper-medium-replay-local --reward segMatch --seed 0
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import offline_data
import otirl_min

ALGO = "iql"
EXP_ADV_MAX = 100.0  # PAPER: advantage weights exp(β·adv) are clipped at 100
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # OTR policy (CORL uses -20)
REWARDS = ("oracle", "ot", "temporalOT", "segMatch", "minDist")

# PAPER: Table 3, per domain. Everything not listed here is shared (see Args defaults).
# PAPER vs OTR: Table 3 lists "Dropout: None" for all domains, while OTR's (and the original IQL's)
# Adroit config uses actor dropout 0.1 although the paper says it kept OTR's values. We follow
# Table 3; `--actor-dropout 0.1` gives OTR's Adroit setting.
# DEVIATION (from OTR, made by the paper itself): state normalization on for MuJoCo and Adroit.
PRESETS = {
    "mujoco": dict(temperature=3.0, expectile=0.7, normalize_states=True, eval_every=10_000),
    "adroit": dict(temperature=0.5, expectile=0.7, normalize_states=True, eval_every=10_000),
    "antmaze": dict(temperature=10.0, expectile=0.9, normalize_states=False, eval_every=50_000),
}
EVAL_EPISODES = {"mujoco": 10, "adroit": 10, "antmaze": 100}


@dataclass
class Args:
    env: str = "hopper-medium-v2"  # dataset id (D4RL, Minari or '<env>-<kind>-local')
    dataset: str | None = None  # HDF5 path (default: the id's file in the D4RL dataset dir)
    reward: Literal["oracle", "ot", "temporalOT", "segMatch", "minDist"] = "oracle"  # or true r
    n_experts: int = 1  # expert trajectories for the labelers (best-matching one per episode)
    metric: Literal["cosine", "euclidean"] = "cosine"  # state distance used by the labelers
    seed: int = 0  # seeds torch, numpy, python and the batch sampler
    steps: int = 1_000_000  # gradient updates
    eval_every: int | None = None  # updates between evaluations (None: preset, 1e4 / AntMaze 5e4)
    eval_episodes: int | None = None  # episodes per evaluation (None: preset, 10 / AntMaze 100)
    eval_max_steps: int | None = None  # cap on evaluation episode length (smoke tests only)
    out: str = "results"  # results root: the run writes <out>/<env>__iql__<reward>__<seed>/
    device: str = "cpu"  # torch device
    resume: bool = False  # continue from the run's checkpoint (weights, optimizers, RNGs, step)
    threads: int = 1  # torch CPU threads (1 is fastest when the other cores are busy)
    deterministic: bool = True  # torch deterministic algorithms on CUDA (CPU kernels already are)
    log_every: int = 1000  # updates between loss logs (each read of a loss is a host sync)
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


class UsageError(Exception):
    """A bad flag or a missing file: printed without a traceback by the command line."""


# flag: (what it must be, the test); None (a preset not yet filled) is not checked.
_AT_LEAST_1 = (">= 1", lambda v: v >= 1)
_POSITIVE = ("> 0 and finite", lambda v: 0 < v < math.inf)
CHECKS = {
    **dict.fromkeys(["steps", "eval_every", "eval_episodes", "eval_max_steps"], _AT_LEAST_1),
    **dict.fromkeys(["batch_size", "n_experts", "threads", "log_every"], _AT_LEAST_1),
    **dict.fromkeys(["actor_lr", "critic_lr", "value_lr"], _POSITIVE),
    "hidden_dims": ("one or more sizes >= 1", lambda v: len(v) > 0 and min(v) >= 1),
    "expectile": ("in (0, 1)", lambda v: 0 < v < 1),
    "gamma": ("in [0, 1)", lambda v: 0 <= v < 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
    "actor_dropout": ("in [0, 1)", lambda v: 0 <= v < 1),
    "temperature": (">= 0 and finite", lambda v: 0 <= v < math.inf),
}


def check_args(args: Args) -> None:
    """Refuse values that would crash later or train on nonsense (NaN fails every test)."""
    for name, (must, ok) in CHECKS.items():
        value = getattr(args, name)
        if value is not None and not ok(value):
            raise UsageError(f"--{name.replace('_', '-')} must be {must}, got {value}")


def resolve(args: Args) -> Args:
    """Fill every None hyperparameter from the preset of the dataset's domain, then check all."""
    if args.reward not in REWARDS:
        raise UsageError(f"unknown reward {args.reward!r}; choose from {', '.join(REWARDS)}")
    try:
        info = offline_data.dataset_info(args.env)
    except ValueError as e:
        raise UsageError(str(e)) from e
    preset = {**PRESETS[info.domain], "eval_episodes": EVAL_EPISODES[info.domain]}
    filled = {k: v for k, v in preset.items() if getattr(args, k) is None}
    args = dataclasses.replace(args, **filled)
    check_args(args)
    return args


# ===== Data =====
@dataclass
class Buffer:
    """All transitions as rows [obs, act, reward, mask, next_obs] of one tensor on the device."""

    rows: torch.Tensor
    obs_mean: torch.Tensor  # state normalization (zeros/ones when off), also used in evaluation
    obs_std: torch.Tensor
    rewards: torch.Tensor  # the relabeled rewards (N,), saved in the checkpoint
    label_info: dict  # relabel()'s statistics
    data_hash: str  # offline_data.dataset_hash of the loaded dataset


def split_batch(batch: torch.Tensor, obs_dim: int, act_dim: int):
    """Buffer rows -> obs, act, reward, mask, next_obs."""
    d, a = obs_dim, act_dim
    return batch[:, :d], batch[:, d : d + a], batch[:, d + a], batch[:, d + a + 1], batch[:, -d:]


def load_buffer(args: Args, info, rewards: np.ndarray | None = None) -> Buffer:
    """Load and relabel the dataset (unless `rewards` is given, e.g. on resume) into a Buffer."""
    label_info: dict = {"labeling_seconds": None}  # on resume: taken from the checkpoint
    try:
        data = offline_data.load_dataset(args.env, args.dataset)
        if rewards is None:
            rewards, label_info = otirl_min.relabel(
                data, args.reward, info.domain, args.n_experts, args.metric, info.obs_dim, info.name
            )
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e)) from e
    if len(rewards) != len(data["rewards"]):
        raise UsageError(f"{len(rewards)} saved rewards for {len(data['rewards'])} transitions")
    obs, next_obs = data["observations"], data["next_observations"]
    mean, std = np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32)
    if args.normalize_states:  # CORL / paper: dataset mean and std + 1e-3
        mean, std = obs.mean(0), obs.std(0) + 1e-3
    # DEVIATION: OTR clips only the critic's input actions to [-1, 1]; we clip once for both
    # (a no-op on D4RL and our SAC-generated data, whose actions lie in [-1, 1]).
    act = np.clip(data["actions"], -1.0, 1.0)
    mask = 1.0 - data["terminals"]  # PAPER: bootstrap through timeouts, not terminals
    cols = [(obs - mean) / std, act, rewards[:, None], mask[:, None], (next_obs - mean) / std]
    rows = torch.as_tensor(np.concatenate(cols, 1).astype(np.float32), device=args.device)
    as_tensor = lambda x: torch.as_tensor(x, device=args.device)  # noqa: E731
    data_hash = offline_data.dataset_hash(data)
    return Buffer(
        rows, as_tensor(mean), as_tensor(std), torch.as_tensor(rewards), label_info, data_hash
    )


# ===== Networks =====
def orthogonal_(layer: nn.Linear, gain: float = math.sqrt(2)) -> nn.Linear:
    # PAPER: orthogonal init; OTR uses gain √2 on every layer, output layers included, zero bias.
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...], dropout: float = 0.0) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [orthogonal_(nn.Linear(d, h)), nn.ReLU()]
        layers += [nn.Dropout(dropout)] if dropout > 0 else []
        d = h
    return nn.Sequential(*layers, orthogonal_(nn.Linear(d, out_dim)))


class EnsembleMLP(nn.Module):
    """`n` independent MLPs evaluated with one batched matmul per layer: x (B, in) -> (n, B, out).

    Member k is initialized exactly as `mlp(...)` would be (same weights for the same RNG state).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], n: int = 2):
        super().__init__()
        nets = [mlp(in_dim, out_dim, hidden) for _ in range(n)]
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        self.weights = nn.ParameterList(
            [torch.stack([ls[i].weight.T for ls in linears]) for i in range(len(linears[0]))]
        )  # (n, in, out) per layer
        self.biases = nn.ParameterList(
            [torch.stack([ls[i].bias[None] for ls in linears]) for i in range(len(linears[0]))]
        )  # (n, 1, out) per layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.expand(len(self.weights[0]), *x.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            x = torch.relu(x) if i < len(self.weights) - 1 else x
        return x


class TwinQ(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = EnsembleMLP(obs_dim + act_dim, 1, hidden, n=2)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], -1)).squeeze(-1)  # (2, B)


class GaussianPolicy(nn.Module):
    """PAPER/OTR: N(tanh(MLP(s)), exp(log_std)²) with a state-independent log-std (init 0)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], dropout: float):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden, dropout)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tanh(self.net(obs)), self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
        """Deterministic (mode) action for evaluation, on normalized observations."""
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None])[0][0].clamp(-1.0, 1.0).cpu().numpy()


# ===== Losses (pure) =====
def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """PAPER: mean of |τ − 1(u ≤ 0)|·u², u = Q − V (weight τ if u > 0, else 1 − τ, as OTR)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.square()).mean()


def awr_weights(adv: torch.Tensor, temperature: float) -> torch.Tensor:
    return torch.exp(adv * temperature).clamp(max=EXP_ADV_MAX)


def td_target(reward, mask, next_v, gamma: float) -> torch.Tensor:
    return reward + gamma * mask * next_v


def gaussian_log_prob(act, mean, log_std) -> torch.Tensor:
    z = (act - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def actor_loss(weights: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    return -(weights * log_prob).mean()


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OTR: sum of the two critics' MSEs (CORL averages them)."""
    return (q - target).square().mean(-1).sum()


# ===== Agent and update =====
@dataclass
class Agent:
    vf: nn.Module
    actor: GaussianPolicy
    qf: TwinQ
    q_target: TwinQ
    v_opt: torch.optim.Optimizer
    aq_opt: torch.optim.Optimizer  # param group 0: actor (cosine LR), group 1: critics
    scheduler: torch.optim.lr_scheduler.LambdaLR
    obs_dim: int
    act_dim: int

    STATE = ("vf", "actor", "qf", "q_target", "v_opt", "aq_opt", "scheduler")  # checkpointed


def make_agent(obs_dim: int, act_dim: int, args: Args) -> Agent:
    h, dev = args.hidden_dims, args.device
    vf = mlp(obs_dim, 1, h).to(dev)
    actor = GaussianPolicy(obs_dim, act_dim, h, args.actor_dropout).to(dev)
    qf = TwinQ(obs_dim, act_dim, h).to(dev)
    q_target = TwinQ(obs_dim, act_dim, h).to(dev).requires_grad_(False)
    q_target.load_state_dict(qf.state_dict())
    fused = {"fused": True} if dev.split(":")[0] in ("cpu", "cuda") else {}
    v_opt = torch.optim.Adam(vf.parameters(), lr=args.value_lr, **fused)
    groups = [
        {"params": list(actor.parameters()), "lr": args.actor_lr},
        {"params": list(qf.parameters()), "lr": args.critic_lr},
    ]
    aq_opt = torch.optim.Adam(groups, **fused)

    def cosine(t: int) -> float:  # PAPER: cosine decay to 0 on the policy only (as OTR)
        return 0.5 * (1 + math.cos(math.pi * min(t, args.steps) / args.steps))

    scheduler = torch.optim.lr_scheduler.LambdaLR(aq_opt, [cosine, lambda t: 1.0])
    return Agent(vf, actor, qf, q_target, v_opt, aq_opt, scheduler, obs_dim, act_dim)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ' ← (1 − τ)·θ' + τ·θ."""
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


def update(agent: Agent, batch: torch.Tensor, args: Args) -> dict:
    """One IQL step in OTR's order (V, actor, Q, Polyak); returns detached losses (no host sync)."""
    obs, act, reward, mask, next_obs = split_batch(batch, agent.obs_dim, agent.act_dim)
    with torch.no_grad():
        q = agent.q_target(obs, act).min(0).values
    v_loss = expectile_loss(q - agent.vf(obs).squeeze(-1), args.expectile)
    optimizer_step(agent.v_opt, v_loss)
    with torch.no_grad():  # the freshly updated V, on s and s' in one pass
        v, next_v = agent.vf(torch.cat([obs, next_obs])).squeeze(-1).chunk(2)
        weights = awr_weights(q - v, args.temperature)
        target = td_target(reward, mask, next_v, args.gamma)
    a_loss = actor_loss(weights, gaussian_log_prob(act, *agent.actor(obs)))
    q_loss = critic_loss(agent.qf(obs, act), target)
    optimizer_step(agent.aq_opt, a_loss + q_loss)  # = separate actor and Q steps (disjoint)
    agent.scheduler.step()
    polyak_update(agent.q_target, agent.qf, args.tau)
    losses = {"value_loss": v_loss, "actor_loss": a_loss, "critic_loss": q_loss}
    return {**{k: v.detach() for k, v in losses.items()}, "advantage": (q - v).mean()}


# ===== Evaluation =====
@torch.no_grad()
def evaluate(actor: GaussianPolicy, env, buffer: Buffer, args: Args, step: int) -> float:
    """Mean return of the deterministic policy over --eval-episodes (offline_data's protocol)."""
    actor.eval()
    policy = lambda obs: actor.act(obs, buffer.obs_mean, buffer.obs_std)  # noqa: E731
    key = (args.seed, step)
    returns = offline_data.evaluate(env, policy, args.eval_episodes, key, args.eval_max_steps)
    actor.train()
    return float(np.mean(returns))


# ===== Checkpoints and summary =====
UNCHECKED = {"out", "dataset", "device", "resume", "threads", "log_every"}  # may change on resume


def atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def rng_state(gen: torch.Generator, device: str) -> dict:
    np_name, np_keys, *np_rest = np.random.get_state()  # noqa: NPY002
    state = {
        "torch": torch.get_rng_state(),
        "sampler": gen.get_state(),
        "numpy": (np_name, torch.as_tensor(np_keys.astype(np.int64)), *np_rest),
        "python": random.getstate(),
    }
    if device.startswith("cuda"):  # dropout on the GPU draws from the CUDA generator
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(gen: torch.Generator, state: dict, device: str) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["sampler"])
    np_name, np_keys, *np_rest = state["numpy"]
    np.random.set_state((np_name, np_keys.numpy().astype(np.uint32), *np_rest))  # noqa: NPY002
    random.setstate(state["python"])
    if "cuda" in state and device.startswith("cuda"):
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def save_checkpoint(path: Path, agent: Agent, gen, buffer: Buffer, progress: dict, args) -> None:
    state = {name: getattr(agent, name).state_dict() for name in Agent.STATE}
    state["rng"] = rng_state(gen, args.device)
    state.update(progress=progress, rewards=buffer.rewards, data_hash=buffer.data_hash)
    state["config"] = dataclasses.asdict(args)
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: Path, args: Args) -> dict:
    """The checkpoint of a run to resume, refused (one line) if unreadable or made otherwise."""
    try:
        ckpt = torch.load(path, weights_only=True, map_location=args.device)
        config = ckpt["config"]
    except Exception as e:  # truncated zip, unpickling error, missing keys: all "unreadable"
        raise UsageError(
            f"{path} is not a readable checkpoint ({type(e).__name__}: {str(e)[:120]}); "
            "delete it to start again, or run without --resume"
        ) from e
    now = dataclasses.asdict(args)
    diff = {
        k: (v, now[k])
        for k, v in config.items()
        if k not in UNCHECKED and now[k] != v and not (isinstance(v, list) and tuple(v) == now[k])
    }
    if diff:
        raise UsageError(f"--resume with settings that differ from the checkpoint's: {diff}")
    return ckpt


def restore(agent: Agent, gen: torch.Generator, ckpt: dict, device: str) -> None:
    for name in Agent.STATE:
        getattr(agent, name).load_state_dict(ckpt[name])
    set_rng_state(gen, ckpt["rng"], device)


def summary(args: Args, progress: dict, label_info: dict) -> dict:
    scores = progress["history"]
    last4 = [s["normalized_score"] for s in scores[-4:]]
    train_s = progress["train_seconds"]
    return {
        "algo": ALGO,
        "env": args.env,
        "reward": args.reward,
        "seed": args.seed,
        "steps": progress["step"],
        "total_steps": args.steps,
        "normalized_scores": scores,
        "normalized_score_avg4": float(np.mean(last4)) if last4 else None,  # PAPER: last 4
        "normalized_score_last": last4[-1] if last4 else None,
        "labeling_seconds": progress["labeling_seconds"],
        "wall_seconds": progress["wall_seconds"],
        "train_seconds": train_s,
        "eval_seconds": progress["eval_seconds"],
        "updates_per_second": progress["step"] / train_s if train_s > 0 else None,
        "first_losses": progress.get("first_losses"),
        "label_info": label_info,
        "config": dataclasses.asdict(args),
        "torch": torch.__version__,
    }


def write_summary(path: Path, payload: dict) -> None:
    text = json.dumps(payload, indent=2, default=_jsonable)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


# ===== Training =====
@dataclass
class Run:
    """One training run: what it trains, on what, and where it writes."""

    args: Args
    info: offline_data.DatasetInfo
    agent: Agent
    buffer: Buffer
    gen: torch.Generator  # the batch sampler's RNG
    env: object  # the gymnasium evaluation env
    writer: SummaryWriter
    progress: dict  # step, history, timings: saved in the checkpoint
    dir: Path
    started: float  # time.perf_counter() at start, for wall_seconds

    def save(self) -> None:
        """Checkpoint and summary.json, both written atomically."""
        p = self.progress
        p["wall_seconds"] = p["wall_before"] + time.perf_counter() - self.started
        save_checkpoint(self.dir / "checkpoint.pt", self.agent, self.gen, self.buffer, p, self.args)
        write_summary(self.dir / "summary.json", self.summary())

    def summary(self) -> dict:
        return summary(self.args, self.progress, json.loads(self.progress["label_info"]))


def new_progress(label_info: dict) -> dict:
    """What a run has done so far; label_info is kept as JSON text (a checkpoint holds no dicts
    of arbitrary objects)."""
    times = dict(train_seconds=0.0, eval_seconds=0.0, wall_seconds=0.0)
    labeling = label_info["labeling_seconds"]
    text = json.dumps(label_info, default=_jsonable)
    return dict(step=0, history=[], **times, labeling_seconds=labeling, label_info=text)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def log_losses(run: Run, losses: dict, step: int, sps: float) -> None:
    for k, v in losses.items():
        run.writer.add_scalar(f"losses/{k}", v.item(), step)
    run.writer.add_scalar("charts/actor_lr", run.agent.aq_opt.param_groups[0]["lr"], step)
    run.writer.add_scalar("charts/SPS", sps, step)


def evaluate_and_save(run: Run, step: int) -> float:
    t_eval = time.perf_counter()
    ret = evaluate(run.agent.actor, run.env, run.buffer, run.args, step)
    score = offline_data.normalized_score(run.info, ret)
    run.progress["eval_seconds"] += time.perf_counter() - t_eval
    run.progress["history"].append({"step": step, "normalized_score": score, "return": ret})
    run.progress["step"] = step
    run.writer.add_scalar("charts/normalized_score", score, step)
    run.writer.add_scalar("charts/episodic_return", ret, step)
    run.save()
    return score


def train(run: Run) -> None:
    args, progress, rows = run.args, run.progress, run.buffer.rows
    interactive = sys.stderr.isatty()
    desc, every = f"{args.env} {args.reward}", 1 if interactive else 60
    bar = tqdm(total=args.steps, initial=progress["step"], desc=desc, mininterval=every)
    t0, n0, sps = time.perf_counter(), progress["step"], 0.0
    for step in range(progress["step"] + 1, args.steps + 1):
        idx = torch.randint(len(rows), (args.batch_size,), generator=run.gen, device=rows.device)
        losses = update(run.agent, rows.index_select(0, idx), args)
        if step == 1:  # kept in summary.json: same seed -> same first losses
            progress["first_losses"] = {k: v.item() for k, v in losses.items()}
        if step % args.log_every == 0 or step == args.steps:
            sps = (step - n0) / (time.perf_counter() - t0)
            log_losses(run, losses, step, sps)
            bar.update(step - bar.n)
            bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
        if step % args.eval_every == 0 or step == args.steps:
            progress["train_seconds"] += time.perf_counter() - t0
            score = evaluate_and_save(run, step)
            bar.set_postfix(SPS=f"{sps:.0f}", score=f"{score:.1f}")
            t0, n0 = time.perf_counter(), step
    bar.close()


def setup_device(args: Args) -> None:
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda"):
        # cuBLAS needs this set before CUDA starts for deterministic algorithms; the CPU kernels
        # used here are deterministic already (tests check bitwise equality).
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        if not torch.cuda.is_available():
            raise UsageError(f"--device {args.device}: CUDA is not available in this torch build")
        if args.deterministic:
            torch.use_deterministic_algorithms(True)


def start_run(args: Args) -> Run:
    """Resolve flags, load (or resume) everything a run needs and open its outputs."""
    started = time.perf_counter()
    args = resolve(args)
    setup_device(args)
    info = offline_data.dataset_info(args.env)
    run_dir = Path(args.out) / f"{args.env}__{ALGO}__{args.reward}__{args.seed}"
    ckpt_path = run_dir / "checkpoint.pt"
    ckpt = load_checkpoint(ckpt_path, args) if args.resume and ckpt_path.exists() else None
    if args.resume and ckpt is None:
        print(f"iql.py: no checkpoint in {run_dir}, starting from scratch", file=sys.stderr)
    seed_everything(args.seed)
    buffer = load_buffer(args, info, None if ckpt is None else ckpt["rewards"].numpy())
    if ckpt is not None and ckpt.get("data_hash") != buffer.data_hash:
        raise UsageError(
            f"--resume: the dataset differs from the one {ckpt_path} was trained on (content "
            "hash); resume with the same file, or start a new run without --resume"
        )
    progress = new_progress(buffer.label_info)
    seed_everything(args.seed)
    agent = make_agent(info.obs_dim, info.act_dim, args)
    gen = torch.Generator(device=args.device).manual_seed(args.seed)
    if ckpt is not None:
        restore(agent, gen, ckpt, args.device)
        progress = ckpt["progress"]
    progress["wall_before"] = progress["wall_seconds"]
    env = offline_data.make_env(info, seed=args.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(run_dir), purge_step=progress["step"])
    if progress["step"] == 0:
        table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
    return Run(args, info, agent, buffer, gen, env, writer, progress, run_dir, started)


def main(args: Args) -> dict:
    """Train IQL as configured by `args`; return the summary (also written to summary.json)."""
    run = start_run(args)
    train(run)
    run.writer.close()
    run.env.close()
    run.save()
    return run.summary()


def cli() -> None:
    try:
        result = main(tyro.cli(Args))
    except UsageError as e:
        print(f"iql.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    keys = ("env", "reward", "seed", "steps", "normalized_score_avg4")
    print(json.dumps({k: result[k] for k in keys}))


if __name__ == "__main__":
    cli()
