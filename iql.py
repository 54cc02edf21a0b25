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
- Speed: the twin critics are one ensemble ([2, in, out] weights, one bmm per layer); Adam is fused;
  the actor and Q steps share one backward and one optimizer call (disjoint parameters and losses,
  so this equals two separate steps); batches are gathered on-device with a torch.Generator; losses
  are read back only every --log-every steps. See benchmarks/iql_update.py for measurements.

Outputs in <out>/<env>__iql__<reward>__<seed>/: TensorBoard events, summary.json (scores per
evaluation, avg4 = mean of the last four, timings) and checkpoint.pt (overwritten at every
evaluation; --resume continues from it and ends bitwise equal to an uninterrupted run).

Example: python iql.py --env hopper-medium-replay-v2 --reward segMatch --seed 0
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

import otirl_min

EXP_ADV_MAX = 100.0  # PAPER: advantage weights exp(β·adv) are clipped at 100
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # OTR policy (CORL uses -20)
REWARDS = ("oracle", "ot", "temporalOT", "segMatch", "minDist")

# PAPER: Table 3, per domain. Everything not listed here is shared (see Args defaults).
# PAPER vs OTR: Table 3 lists "Dropout: None" for all domains, while OTR's (and the original IQL's)
# Adroit config uses actor dropout 0.1 although the paper says it kept OTR's values. We follow
# Table 3; `--actor-dropout 0.1` gives OTR's Adroit setting.
# DEVIATION (from OTR, made by the paper itself): state normalization on for MuJoCo and Adroit.
PRESETS = {
    "mujoco": dict(temperature=3.0, expectile=0.7, actor_dropout=0.0, normalize_states=True,
                   eval_every=10_000, eval_episodes=10),
    "adroit": dict(temperature=0.5, expectile=0.7, actor_dropout=0.0, normalize_states=True,
                   eval_every=10_000, eval_episodes=10),
    "antmaze": dict(temperature=10.0, expectile=0.9, actor_dropout=0.0, normalize_states=False,
                    eval_every=50_000, eval_episodes=100),
}  # fmt: skip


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
    expectile: float | None = None  # expectile τ of the value loss
    actor_dropout: float | None = None  # dropout after the actor's hidden layers (training only)
    normalize_states: bool | None = None  # obs ← (obs − mean) / (std + 1e-3), also in evaluation
    batch_size: int = 256  # transitions per update
    hidden_dims: tuple[int, ...] = (256, 256)  # hidden layers of V, Q1, Q2 and the actor
    gamma: float = 0.99  # discount
    tau: float = 5e-3  # Polyak rate of the Q target
    actor_lr: float = 3e-4  # policy learning rate, cosine-decayed to 0 over --steps
    critic_lr: float = 3e-4  # Q learning rate (constant)
    value_lr: float = 3e-4  # V learning rate (constant)


class UsageError(Exception):
    """A bad flag or a missing file: printed without a traceback by the command line."""


def resolve(args: Args) -> Args:
    """Fill every None hyperparameter from the preset of the dataset's domain."""
    if args.reward not in REWARDS:
        raise UsageError(f"unknown reward {args.reward!r}; choose from {', '.join(REWARDS)}")
    try:
        info = otirl_min.dataset_info(args.env)
    except ValueError as e:
        raise UsageError(str(e)) from e
    preset = PRESETS[info.domain]
    filled = {k: v for k, v in preset.items() if getattr(args, k) is None}
    return dataclasses.replace(args, **filled)


# ===== Data =====
def load_buffer(args: Args, info, rewards: np.ndarray | None = None) -> tuple[torch.Tensor, dict]:
    """Load and relabel the dataset (unless `rewards` is given, e.g. on resume); pack the rows
    [obs, act, reward, mask, next_obs] of all transitions into one tensor on the device."""
    label_info: dict = {"labeling_seconds": None}  # on resume: taken from the checkpoint
    try:
        data = otirl_min.load_dataset(args.env, args.dataset)
        if rewards is None:
            rewards, label_info = otirl_min.relabel(
                data, args.reward, info, n_experts=args.n_experts, metric=args.metric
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
    packed = torch.as_tensor(np.concatenate(cols, 1).astype(np.float32), device=args.device)
    stats = {"obs_mean": torch.as_tensor(mean, device=args.device),
             "obs_std": torch.as_tensor(std, device=args.device)}  # fmt: skip
    return packed, {**stats, "label_info": label_info, "rewards": torch.as_tensor(rewards)}


def split_batch(batch: torch.Tensor, obs_dim: int, act_dim: int):
    d, a = obs_dim, act_dim
    return batch[:, :d], batch[:, d : d + a], batch[:, d + a], batch[:, d + a + 1], batch[:, -d:]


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

    def __post_init__(self):
        self.target_params = list(self.q_target.parameters())
        self.online_params = list(self.qf.parameters())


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
    # PAPER: cosine decay to 0 on the policy only (optax.cosine_decay_schedule, as OTR).
    cosine = lambda t: 0.5 * (1 + math.cos(math.pi * min(t, args.steps) / args.steps))  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(aq_opt, [cosine, lambda t: 1.0])
    return Agent(vf, actor, qf, q_target, v_opt, aq_opt, scheduler, obs_dim, act_dim)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def update(agent: Agent, batch: torch.Tensor, args: Args) -> dict[str, torch.Tensor]:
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
    torch._foreach_lerp_(agent.target_params, agent.online_params, args.tau)  # Polyak
    return {"value_loss": v_loss.detach(), "actor_loss": a_loss.detach(),
            "critic_loss": q_loss.detach(), "advantage": (q - v).mean()}  # fmt: skip


# ===== Evaluation =====
@torch.no_grad()
def evaluate(actor: GaussianPolicy, env, data: dict, args: Args, step: int) -> float:
    """Mean return of the deterministic policy; episode seeds depend on (seed, step, episode) only,
    so a resumed run sees exactly the same start states."""
    actor.eval()
    returns = []
    for ep in range(args.eval_episodes):
        ep_seed = np.random.SeedSequence([args.seed, step, ep]).generate_state(1)[0]
        obs, _ = env.reset(seed=int(ep_seed))
        ret, t, done = 0.0, 0, False
        while not done:
            action = actor.act(obs, data["obs_mean"], data["obs_std"])
            obs, r, terminated, truncated, _ = env.step(action)
            ret, t = ret + float(r), t + 1
            done = terminated or truncated or t == args.eval_max_steps
        returns.append(ret)
    actor.train()
    return float(np.mean(returns))


# ===== Checkpoints and summary =====
UNCHECKED = {"out", "dataset", "device", "resume", "threads", "log_every"}  # may change on resume


def atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(path: Path, agent: Agent, gen: torch.Generator, data: dict, progress: dict,
                    args: Args) -> None:  # fmt: skip
    np_state = np.random.get_state()  # noqa: NPY002
    state = {name: getattr(agent, name).state_dict() for name in
             ("vf", "actor", "qf", "q_target", "v_opt", "aq_opt", "scheduler")}  # fmt: skip
    state["rng"] = {"torch": torch.get_rng_state(), "sampler": gen.get_state(),
                    "numpy": (np_state[0], torch.as_tensor(np_state[1].astype(np.int64)),
                              *np_state[2:]), "python": random.getstate()}  # fmt: skip
    state.update(progress=progress, rewards=data["rewards"], config=dataclasses.asdict(args))
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: Path, args: Args) -> dict:
    ckpt = torch.load(path, weights_only=True, map_location=args.device)
    now = dataclasses.asdict(args)
    diff = {k: (v, now[k]) for k, v in ckpt["config"].items() if k not in UNCHECKED and now[k] != v
            and not (isinstance(v, list) and tuple(v) == now[k])}  # fmt: skip
    if diff:
        raise UsageError(f"--resume with settings that differ from the checkpoint's: {diff}")
    return ckpt


def restore(agent: Agent, gen: torch.Generator, ckpt: dict) -> None:
    for name in ("vf", "actor", "qf", "q_target", "v_opt", "aq_opt", "scheduler"):
        getattr(agent, name).load_state_dict(ckpt[name])
    rng = ckpt["rng"]
    torch.set_rng_state(rng["torch"])
    gen.set_state(rng["sampler"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
    random.setstate(rng["python"])


def summary(args: Args, progress: dict, label_info: dict) -> dict:
    scores = progress["history"]
    last4 = [s["normalized_score"] for s in scores[-4:]]
    train_s = progress["train_seconds"]
    return {
        "env": args.env, "reward": args.reward, "seed": args.seed, "steps": progress["step"],
        "total_steps": args.steps, "normalized_scores": scores,
        "normalized_score_avg4": float(np.mean(last4)) if last4 else None,  # PAPER: avg of last 4
        "normalized_score_last": last4[-1] if last4 else None,
        "labeling_seconds": progress["labeling_seconds"], "wall_seconds": progress["wall_seconds"],
        "train_seconds": train_s, "eval_seconds": progress["eval_seconds"],
        "updates_per_second": progress["step"] / train_s if train_s > 0 else None,
        "first_losses": progress.get("first_losses"), "label_info": label_info,
        "config": dataclasses.asdict(args), "torch": torch.__version__,
    }  # fmt: skip


def write_summary(path: Path, payload: dict) -> None:
    text = json.dumps(payload, indent=2, default=_jsonable)
    atomic_write(path, lambda tmp: tmp.write_text(text))


# ===== Training =====
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def log_losses(writer: SummaryWriter, losses: dict, agent: Agent, step: int, sps: float) -> None:
    for k, v in losses.items():
        writer.add_scalar(f"losses/{k}", v.item(), step)
    writer.add_scalar("charts/actor_lr", agent.aq_opt.param_groups[0]["lr"], step)
    writer.add_scalar("charts/SPS", sps, step)


def train(args: Args, agent: Agent, packed, gen, env, info, data, writer, progress, save) -> None:
    bar = tqdm(total=args.steps, initial=progress["step"], desc=f"{args.env} {args.reward}",
               mininterval=1 if sys.stderr.isatty() else 60)  # fmt: skip
    t0, n0, sps = time.perf_counter(), progress["step"], 0.0
    for step in range(progress["step"] + 1, args.steps + 1):
        idx = torch.randint(len(packed), (args.batch_size,), generator=gen, device=packed.device)
        losses = update(agent, packed.index_select(0, idx), args)
        if step == 1:  # kept in summary.json: same seed -> same first losses
            progress["first_losses"] = {k: v.item() for k, v in losses.items()}
        if step % args.log_every == 0 or step == args.steps:
            sps = (step - n0) / (time.perf_counter() - t0)
            log_losses(writer, losses, agent, step, sps)
            bar.update(step - bar.n)
            bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
        if step % args.eval_every == 0 or step == args.steps:
            progress["train_seconds"] += time.perf_counter() - t0
            t_eval = time.perf_counter()
            ret = evaluate(agent.actor, env, data, args, step)
            score = otirl_min.normalized_score(info, ret)
            progress["eval_seconds"] += time.perf_counter() - t_eval
            progress["history"].append({"step": step, "normalized_score": score, "return": ret})
            progress["step"] = step
            writer.add_scalar("charts/normalized_score", score, step)
            writer.add_scalar("charts/episodic_return", ret, step)
            bar.set_postfix(SPS=f"{sps:.0f}", score=f"{score:.1f}")
            save(step)
            t0, n0 = time.perf_counter(), step
    bar.close()


def main(args: Args) -> dict:
    """Train IQL as configured by `args`; return the summary (also written to summary.json)."""
    t_start = time.perf_counter()
    args = resolve(args)
    torch.set_num_threads(args.threads)
    if args.deterministic and args.device != "cpu":  # the CPU kernels used here are already
        torch.use_deterministic_algorithms(True)  # deterministic (tests check bitwise equality)
    info = otirl_min.dataset_info(args.env)
    run_dir = Path(args.out) / f"{args.env}__iql__{args.reward}__{args.seed}"
    ckpt_path = run_dir / "checkpoint.pt"
    ckpt = load_checkpoint(ckpt_path, args) if args.resume and ckpt_path.exists() else None
    if args.resume and ckpt is None:
        print(f"iql.py: no checkpoint in {run_dir}, starting from scratch", file=sys.stderr)
    seed_everything(args.seed)
    packed, data = load_buffer(args, info, None if ckpt is None else ckpt["rewards"].numpy())
    progress = {"step": 0, "history": [], "train_seconds": 0.0, "eval_seconds": 0.0,
                "wall_seconds": 0.0, "labeling_seconds": data["label_info"]["labeling_seconds"],
                "label_info": json.dumps(data["label_info"], default=_jsonable)}  # fmt: skip
    seed_everything(args.seed)
    agent = make_agent(info.obs_dim, info.act_dim, args)
    gen = torch.Generator(device=args.device).manual_seed(args.seed)
    if ckpt is not None:
        restore(agent, gen, ckpt)
        progress = ckpt["progress"]
    wall0 = progress["wall_seconds"]
    env = otirl_min.make_env(info, seed=args.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(run_dir), purge_step=progress["step"])
    if progress["step"] == 0:
        rows = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + rows)
    label_info = json.loads(progress["label_info"])

    def save(step: int) -> None:
        progress["wall_seconds"] = wall0 + time.perf_counter() - t_start
        save_checkpoint(ckpt_path, agent, gen, data, progress, args)
        write_summary(run_dir / "summary.json", summary(args, progress, label_info))

    train(args, agent, packed, gen, env, info, data, writer, progress, save)
    writer.close()
    env.close()
    progress["wall_seconds"] = wall0 + time.perf_counter() - t_start
    result = summary(args, progress, label_info)
    write_summary(run_dir / "summary.json", result)
    return result


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


def cli() -> None:
    try:
        result = main(tyro.cli(Args))
    except UsageError as e:
        print(f"iql.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: result[k] for k in ("env", "reward", "seed", "steps",
                                             "normalized_score_avg4")}))  # fmt: skip


if __name__ == "__main__":
    cli()
