"""ReBRAC and TD3+BC on D4RL-style datasets relabeled by an IRL reward from otirl_min.

The paper's second offline learner (Dong, Omori & Ross 2025, §5.1, App. A.3, Tables 5-10) is
ReBRAC (Tarasov et al. 2023) from CORL, whose reference code is JAX; this is a PyTorch port of
that code (CORL algorithms/offline/rebrac.py):
- actor 3 x 256 ReLU -> tanh, no LayerNorm; twin critics 3 x [Linear -> ReLU -> LayerNorm] -> 1;
  EDAC init (hidden weights U(±1/√fan_in), hidden biases 0.1, last layer U(±1e-3) actor and
  U(±3e-3) critic);
- critic target  y = r + γ(1 − d)(min_i Q'_i(s', ã') − β_c Σ_dims (ã' − a'_data)²),
  ã' = clip(π'(s') + clip(N(0, 0.2²), ±0.5), ±1), a'_data the dataset's next action;
  critic loss MSE_1 + MSE_2, every step;
- actor loss  mean[β_a Σ_dims (π(s) − a)² − λ min_i Q_i(s, π(s))], λ = 1 / mean|min Q| (detached),
  with the critic after this step's update, every 2nd step; on those steps Polyak (τ 5e-3) on
  both targets, the actor target toward the actor *before* this step's actor update (CORL).

--preset default: CORL's per-dataset configs; --preset tuned: the paper's Tables 9-10 with the
changes of App. A.3; --td3bc: TD3+BC as the paper describes it (p. 24), the untuned reduction of
ReBRAC to β_c = 0, β_a = 1 with 2-layer nets, no LayerNorm, batch 256; --td3bc --preset tuned:
the ReBRAC repo's tuned per-dataset β_a instead (see TD3BC below). The tuning grid of App. A.3
is rebrac_grid.py, a driver that imports this file.

Reading order: the presets (data), Args, the data, the networks, the pure losses, `update` (one
ReBRAC step), the training loop; checks, checkpoints, summary.json, TensorBoard: bookkeeping.py.
Outputs in <out>/<env>__<algo>__<reward>__<seed>/ (algo: rebrac, rebrac-tuned, td3bc or
td3bc-tuned), as iql.py's; --resume ends bitwise equal to an uninterrupted run.

IMPL NOTES
- Speed (benchmarks/rebrac_update.py): fused Adam; the actor's loss is backpropagated only into
  the actor's weights (`backward(inputs=...)`), so the critic weight gradients that a plain port
  computes and throws away are skipped; batches are gathered on-device from one packed tensor.

Example: python rebrac.py --env hopper-medium-replay-local --reward segMatch --preset tuned
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import tyro

import bookkeeping as bk
import offline_data

REWARDS = ("oracle", "ot", "temporalOT", "segMatch", "minDist")
IRL = ("ot", "temporalOT", "segMatch", "minDist")

# ===== Presets (CORL configs/offline/rebrac == tinkoff-ai/ReBRAC configs/rebrac)
# Per domain: batch, actor lr, critic lr, γ, oracle reward scale (CORL's normalize_reward).
DOMAIN = {
    "mujoco": dict(batch_size=1024, actor_lr=1e-3, critic_lr=1e-3, gamma=0.99, reward_scale=1.0),
    "adroit": dict(batch_size=256, actor_lr=3e-4, critic_lr=3e-4, gamma=0.99, reward_scale=1.0),
    "antmaze": dict(batch_size=256, actor_lr=3e-4, critic_lr=5e-5, gamma=0.999, reward_scale=100.0),
}
# (actor_bc, critic_bc) per dataset, CORL's ReBRAC configs.
# fmt: off
CORL = {
    "halfcheetah-random": (0.001, 0.1), "halfcheetah-medium": (0.001, 0.01),
    "halfcheetah-expert": (0.01, 0.01), "halfcheetah-medium-expert": (0.01, 0.1),
    "halfcheetah-medium-replay": (0.01, 0.001),
    "hopper-random": (0.001, 0.01), "hopper-medium": (0.01, 0.01), "hopper-expert": (0.1, 0.1),
    "hopper-medium-expert": (0.1, 0.01), "hopper-medium-replay": (0.05, 0.5),
    "walker2d-random": (0.01, 0.0), "walker2d-medium": (0.05, 0.1), "walker2d-expert": (0.01, 0.5),
    "walker2d-medium-expert": (0.01, 0.01), "walker2d-medium-replay": (0.05, 0.01),
    "pen-human": (0.1, 0.5), "pen-cloned": (0.05, 0.5), "pen-expert": (0.01, 0.01),
    "door-human": (0.1, 0.1), "door-cloned": (0.01, 0.1), "door-expert": (0.05, 0.01),
    "hammer-human": (0.01, 0.5), "hammer-cloned": (0.1, 0.5), "hammer-expert": (0.01, 0.01),
    "relocate-human": (0.1, 0.01), "relocate-cloned": (0.1, 0.01), "relocate-expert": (0.05, 0.01),
    "antmaze-umaze": (0.003, 0.002), "antmaze-umaze-diverse": (0.003, 0.001),
    "antmaze-medium-play": (0.001, 0.0005), "antmaze-medium-diverse": (0.001, 0.0),
    "antmaze-large-play": (0.002, 0.001), "antmaze-large-diverse": (0.002, 0.002),
}
# fmt: on
# PAPER: Table 9 (MuJoCo; OT, TemporalOT, Seg-match, Min-Dist) and Table 10 (pen, AntMaze; OT,
# Seg-match): (actor_bc, critic_bc) per (dataset, reward). Table 10 calls antmaze-umaze
# "antmaze-umaze-play".
T9 = {
    "hopper-medium-replay": [(0.01, 0.5), (0.01, 0.5), (0.1, 0.001), (0.01, 0.5)],
    "hopper-medium": [(0.01, 0.1), (0.01, 0), (0.05, 0.5), (0.01, 0.5)],
    "hopper-medium-expert": [(0.05, 0.1), (0.05, 0.5), (0.5, 0.001), (0.1, 0)],
    "halfcheetah-medium-replay": [(0.001, 0.5), (0.001, 0.5), (0.01, 0.5), (0.001, 0.1)],
    "halfcheetah-medium": [(0.001, 0.5), (0.001, 0.5), (0.05, 0.001), (0.001, 0.1)],
    "halfcheetah-medium-expert": [(0.01, 0.001), (0.01, 0), (0.05, 0.5), (0.01, 0)],
    "walker2d-medium-replay": [(0.1, 0.5), (0.05, 0.5), (0.05, 0.5), (0.01, 0.1)],
    "walker2d-medium": [(0.05, 0.5), (0.01, 0.5), (0.05, 0.5), (0.01, 0.1)],
    "walker2d-medium-expert": [(0.05, 0.1), (0.01, 0.1), (0.01, 0.01), (0.01, 0.001)],
}
T10 = {
    "pen-human": [(0.01, 0.001), (0.1, 0.01)],
    "pen-cloned": [(0.05, 0.5), (0.1, 0.1)],
    "antmaze-umaze": [(0.01, 0.001), (0.01, 0.001)],
    "antmaze-umaze-diverse": [(0.1, 0.01), (0.01, 0.1)],
    "antmaze-medium-play": [(0.001, 0.001), (0.01, 0.001)],
    "antmaze-medium-diverse": [(0.002, 0.1), (0.01, 0.1)],
    "antmaze-large-play": [(0.001, 0), (0.002, 0.1)],
    "antmaze-large-diverse": [(0.001, 0.001), (0.002, 0.001)],
}
TUNED = {
    **{(d, r): c for d, cs in T9.items() for r, c in zip(IRL, cs, strict=True)},
    **{(d, r): c for d, cs in T10.items() for r, c in zip(("ot", "segMatch"), cs, strict=True)},
}
# TD3+BC (Table 8). PAPER p. 24: TD3+BC is "a reduction to an untuned primitive ReBRAC", critic
# coefficient 0 and actor coefficient 1, without ReBRAC's larger nets, batch and LayerNorm: so
# --td3bc runs the ReBRAC code with (actor_bc, critic_bc) = TD3BC_PAPER, 2 hidden layers, no
# LayerNorm, batch 256, lr 3e-4 (AntMaze critic lr 5e-5, γ 0.99, rewards x100, as the ReBRAC
# repo's configs/td3_bc). `--td3bc --preset tuned` takes that repo's tuned actor_bc per dataset
# (below) instead. Neither is CORL's separate td3_bc.py (α = 2.5, Q1 only, normalized states,
# AntMaze r − 1), which `--td3bc --actor-bc 0.133 --normalize-states` approaches on hopper
# (β_a = 1/(α·act_dim)).
TD3BC_PAPER = (1.0, 0.0)
TD3BC_SOURCE = "PAPER p. 24: TD3+BC as untuned ReBRAC, β_a 1, β_c 0"
# fmt: off
TD3BC = {
    "halfcheetah-random": 0.001, "halfcheetah-medium": 0.01, "halfcheetah-expert": 0.4,
    "halfcheetah-medium-expert": 0.1, "halfcheetah-medium-replay": 0.05,
    "hopper-random": 0.4, "hopper-medium": 0.05, "hopper-expert": 0.1,
    "hopper-medium-expert": 0.4, "hopper-medium-replay": 0.4,
    "walker2d-random": 0.001, "walker2d-medium": 0.4, "walker2d-expert": 0.05,
    "walker2d-medium-expert": 0.05, "walker2d-medium-replay": 0.1,
    "pen-human": 0.1, "pen-cloned": 0.4, "pen-expert": 0.4, "door-human": 0.1,
    "door-cloned": 0.4, "door-expert": 0.1, "hammer-human": 0.4, "hammer-cloned": 0.4,
    "hammer-expert": 0.4, "relocate-human": 0.1, "relocate-cloned": 0.1, "relocate-expert": 0.4,
    "antmaze-umaze": 0.4, "antmaze-umaze-diverse": 0.4, "antmaze-medium-play": 0.003,
    "antmaze-medium-diverse": 0.003, "antmaze-large-play": 0.003, "antmaze-large-diverse": 0.003,
}
# fmt: on
# PAPER: "evaluation criterion the same as IQL": every 1e4 updates x 10 episodes, AntMaze 5e4 x
# 100 (CORL's ReBRAC evaluates every 5e3 x 10); avg4 of the last four.
EVAL = {"mujoco": (10_000, 10), "adroit": (10_000, 10), "antmaze": (50_000, 100)}


@dataclass
class Args(bk.OfflineFlags):
    # Inherited (bookkeeping.py): --out, --resume, --device, ..., --env, --reward, --seed, --steps
    preset: Literal["default", "tuned"] = "default"  # CORL's configs, or the paper's Tables 9-10
    td3bc: bool = False  # TD3+BC (Table 8): β_c 0, β_a 1 (--preset tuned: the repo's tuned β_a)
    # Algorithm; None = the preset's value
    actor_bc: float | None = None  # β_a: weight of Σ_dims (π(s) − a)² in the actor loss
    critic_bc: float | None = None  # β_c: weight of Σ_dims (ã' − a'_data)² in the critic target
    batch_size: int | None = None  # transitions per update
    actor_lr: float | None = None  # Adam learning rate of the actor
    critic_lr: float | None = None  # Adam learning rate of the critics
    gamma: float | None = None  # discount, in [0, 1)
    reward_scale: float | None = None  # oracle rewards x this (CORL: AntMaze 100, else 1)
    hidden_dim: int = 256  # width of every hidden layer
    n_layers: int | None = None  # hidden layers of actor and critics (ReBRAC 3, TD3+BC 2)
    critic_ln: bool | None = None  # LayerNorm after each critic ReLU (ReBRAC yes, TD3+BC no)
    normalize_states: bool = False  # obs ← (obs − mean) / (std + 1e-3), as CORL's TD3+BC
    tau: float = 5e-3  # Polyak rate of both targets (moved on actor steps only)
    policy_noise: float = 0.2  # std of the target policy's smoothing noise
    noise_clip: float = 0.5  # clip of that noise
    policy_freq: int = 2  # actor and target updates every this many critic updates
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16: autocast matmuls (see README evidence)


UsageError = bk.UsageError
AT_LEAST_1 = ["batch_size", "hidden_dim", "n_layers", "policy_freq"]
CHECKS = {
    **bk.OFFLINE_CHECKS,
    **dict.fromkeys(AT_LEAST_1, bk.AT_LEAST_1),
    **dict.fromkeys(["actor_lr", "critic_lr", "reward_scale"], bk.POSITIVE),
    **dict.fromkeys(["actor_bc", "critic_bc", "policy_noise", "noise_clip"], bk.NON_NEGATIVE),
    "gamma": ("in [0, 1)", lambda v: 0 <= v < 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
}
# With bookkeeping's: resuming may change these (grid, grid_seeds: in the records of runs from
# before the grid had flags of its own, rebrac_grid.py).
UNCHECKED = {"dataset", "grid", "grid_seeds"}


def algo_name(args: Args) -> str:
    tuned = "-tuned" if args.preset == "tuned" else ""
    return ("td3bc" if args.td3bc else "rebrac") + tuned


def preset_key(info: offline_data.DatasetInfo) -> str:
    """The config name of a dataset id: hopper-medium-replay-v2 / -local / Minari -> D4RL's."""
    if info.minari_id is not None:  # mujoco/hopper/medium-v0, D4RL/pen/human-v2, D4RL/antmaze/..
        env, kind = info.name.split("/")[1:]
        return f"{env}-{kind.rsplit('-v', 1)[0]}"
    if info.name.endswith("-local"):
        return info.name.removesuffix("-local")
    return info.name.rsplit("-", 1)[0]  # drop D4RL's -v2 / -v1 / -v0


# Where the preset's (actor_bc, critic_bc) came from: in summary.json as coefficients_source.
FALLBACK = "CORL's ReBRAC config: Tables 9-10 have no entry, with the tuned preset's batch, γ, lr"


def coefficients(args: Args, info) -> tuple[tuple[float, float], str]:
    """(actor_bc, critic_bc) of the chosen preset for this dataset and reward, and their source."""
    key = preset_key(info)
    table = "Table 9" if key in T9 else "Table 10"
    if args.td3bc and args.preset == "default":
        found, source = TD3BC_PAPER, TD3BC_SOURCE
    elif args.td3bc:
        found = (TD3BC[key], 0.0) if key in TD3BC else None
        source = "the ReBRAC repo's tuned configs/td3_bc"
    elif args.preset == "tuned" and (key, args.reward) in TUNED:
        found, source = TUNED[(key, args.reward)], f"PAPER {table}"
    else:
        # PAPER: Tables 9-10 have no oracle entry (the paper's oracle column is ReBRAC's own tuned
        # config), no door/hammer/relocate and no TemporalOT/Min-Dist outside MuJoCo; there we use
        # CORL's coefficients, which is what "untuned" meant for Table 5.
        found, source = CORL.get(key), "CORL's ReBRAC config"
        if args.preset == "tuned" and args.reward != "oracle":
            source = FALLBACK
    if found is None:
        raise UsageError(
            f"no {algo_name(args)} coefficients for {info.name} (config {key!r}); "
            "pass --actor-bc and --critic-bc"
        )
    return found, source


def coefficients_source(args: Args) -> str:
    """Where a resolved run's (actor_bc, critic_bc) came from: its preset's source, or the flags."""
    info = offline_data.dataset_info(args.env)
    try:
        found, source = coefficients(args, info)
    except UsageError:
        return "--actor-bc / --critic-bc"
    return source if found == (args.actor_bc, args.critic_bc) else "--actor-bc / --critic-bc"


def resolve(args: Args) -> Args:
    """Fill every None hyperparameter from the preset, then check all values."""
    info = bk.offline_info(args, REWARDS)
    preset = dict(DOMAIN[info.domain], n_layers=3, critic_ln=True)
    preset["eval_every"], preset["eval_episodes"] = EVAL[info.domain]
    if args.td3bc:
        preset.update(batch_size=256, actor_lr=3e-4, n_layers=2, critic_ln=False)
        preset.update(critic_lr=5e-5 if info.domain == "antmaze" else 3e-4, gamma=0.99)
    elif args.preset == "tuned" and args.reward != "oracle":
        # PAPER: App. A.3, MuJoCo batch 256; AntMaze γ 0.99 and lr 3e-4 for actor and critic
        # (γ 0.999 "is incompatible" with the dense IRL rewards).
        if info.domain == "mujoco":
            preset["batch_size"] = 256
        if info.domain == "antmaze":
            preset.update(gamma=0.99, actor_lr=3e-4, critic_lr=3e-4)
    source = None
    if args.actor_bc is None or args.critic_bc is None:
        (preset["actor_bc"], preset["critic_bc"]), source = coefficients(args, info)
    filled = {k: v for k, v in preset.items() if getattr(args, k) is None}
    args = dataclasses.replace(args, **filled)
    bk.check_flags(args, CHECKS)
    bk.check_tracking(args)
    if source == FALLBACK:
        print(
            f"rebrac.py: Tables 9-10 have no {args.reward} entry for {preset_key(info)}: CORL's "
            f"coefficients (actor_bc {args.actor_bc:g}, critic_bc {args.critic_bc:g}) with the "
            f"tuned preset's batch {args.batch_size}, γ {args.gamma:g}, lr "
            f"{args.actor_lr:g}/{args.critic_lr:g}",
            file=sys.stderr,
        )
    return args


# ===== Data =====
def load_buffer(args: Args, info, ckpts: list | None = None) -> bk.Buffer:
    """The dataset relabeled by --reward (on resume: the checkpoint's rewards) as one tensor of
    rows [obs, act, reward, mask = 1 − terminal, next_obs, next_act] (bk.pack_buffer)."""
    data, labels = bk.load_labeled(args, info, ckpts)
    if ckpts is None and args.reward == "oracle":
        # PAPER: the ReBRAC oracle is ReBRAC's own setup (CORL): the dataset's rewards, AntMaze
        # x100 (normalize_reward), not IQL's 1000 / (max - min return) scaling.
        labels.rewards = torch.as_tensor((data["rewards"] * args.reward_scale).astype(np.float32))
        labels.label_info.update(scale=args.reward_scale, bias=0.0)
    # DEVIATION: on D4RL's AntMaze files the transitions dropped as episode ends are those where
    # infos/goal changes (OTR's timeout fix, offline_data.load_dataset), the same episodes the
    # labelers see; CORL's ReBRAC drops the ones its `timeouts` flag, so a few transitions differ.
    return bk.pack_buffer(args, data, labels, extra=(data["next_actions"],))


# ===== Networks =====
@torch.no_grad()
def edac_init_(weight, bias, fan_in: int, last_scale: float | None = None) -> None:
    """CORL's ReBRAC init: hidden U(±1/√fan_in) weights, 0.1 biases; last layer U(±last_scale)."""
    if last_scale is None:
        weight.uniform_(-1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in))
        bias.fill_(0.1)
    else:
        weight.uniform_(-last_scale, last_scale)
        bias.uniform_(-last_scale, last_scale)


class Actor(nn.Module):
    """Deterministic policy tanh(MLP(s)): n_layers x [Linear -> ReLU], no LayerNorm."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, n_layers: int):
        super().__init__()
        dims = [obs_dim] + [hidden] * n_layers + [act_dim]
        self.layers = nn.ModuleList(map(nn.Linear, dims[:-1], dims[1:]))
        for k, layer in enumerate(self.layers):
            last = k == len(self.layers) - 1
            edac_init_(layer.weight, layer.bias, layer.in_features, 1e-3 if last else None)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs
        for layer in self.layers[:-1]:
            x = layer(x).relu_()  # in place: Linear's backward needs only its input
        return torch.tanh(self.layers[-1](x)).float()  # float32 also under bf16 autocast

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None])[0].cpu().numpy()


def critic_mlp(in_dim: int, hidden: int, n_layers: int, layer_norm: bool) -> nn.Sequential:
    """n_layers x [Linear -> ReLU -> LayerNorm] -> Linear(1); LayerNorm eps 1e-6 as Flax's."""
    layers, d = [], in_dim
    for _ in range(n_layers):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        layers += [nn.LayerNorm(hidden, eps=1e-6)] if layer_norm else []
        d = hidden
    net = nn.Sequential(*layers, nn.Linear(d, 1))
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for k, lin in enumerate(linears):
        edac_init_(lin.weight, lin.bias, lin.in_features, 3e-3 if k == n_layers else None)
    return net


class TwinCritic(nn.Module):
    """Two critics on [s, a]: (obs, act) -> (2, B), as Flax's vmapped pair. Two modules, not one
    batched-matmul ensemble as iql.py: at batch 1024 a stacked (2, B, 256) activation (2 MB) no
    longer fits this CPU's L2 cache and its ReLU/LayerNorm passes ran 3-4x slower (benchmark)."""

    def __init__(self, in_dim: int, hidden: int, n_layers: int, layer_norm: bool):
        super().__init__()
        self.qs = nn.ModuleList(critic_mlp(in_dim, hidden, n_layers, layer_norm) for _ in range(2))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs]).float()  # as Actor.forward


# ===== Losses (pure) =====
def bc_penalty(action: torch.Tensor, data_action: torch.Tensor) -> torch.Tensor:
    """PAPER/ReBRAC: Σ over action dimensions of the squared difference (not a mean)."""
    return (action - data_action).square().sum(-1)


def critic_target(reward, mask, next_q, next_pi, next_act, gamma: float, critic_bc: float):
    """y = r + γ·mask·(min Q'(s', ã') − β_c Σ (ã' − a'_data)²); next_q is already the min."""
    return reward + gamma * mask * (next_q - critic_bc * bc_penalty(next_pi, next_act))


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Σ over the critics of their MSE (q: (n, B))."""
    return (q - target).square().mean(-1).sum()


def actor_loss(pi, act, q_min, actor_bc: float, normalize_q: bool = True) -> torch.Tensor:
    """mean[β_a Σ (π(s) − a)² − λ min Q(s, π(s))], λ = 1 / mean|min Q| detached."""
    lam = 1.0 / q_min.abs().mean().detach() if normalize_q else 1.0
    return (actor_bc * bc_penalty(pi, act) - lam * q_min).mean()


# ===== Agent and update =====
@dataclass
class Agent:
    actor: Actor
    actor_target: Actor
    critic: TwinCritic
    critic_target: TwinCritic
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    obs_dim: int
    act_dim: int

    STATE = ("actor", "actor_target", "critic", "critic_target", "actor_opt", "critic_opt")


def make_agent(obs_dim: int, act_dim: int, args: Args) -> Agent:
    h, n, dev = args.hidden_dim, args.n_layers, args.device
    actor = Actor(obs_dim, act_dim, h, n).to(dev)
    critic = TwinCritic(obs_dim + act_dim, h, n, args.critic_ln).to(dev)
    actor_target = Actor(obs_dim, act_dim, h, n).to(dev).requires_grad_(False)
    critic_target = TwinCritic(obs_dim + act_dim, h, n, args.critic_ln).to(dev)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.requires_grad_(False).load_state_dict(critic.state_dict())
    fused = {"fused": True} if dev.split(":")[0] in ("cpu", "cuda") else {}
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **fused)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, **fused)
    return Agent(
        actor, actor_target, critic, critic_target, actor_opt, critic_opt, obs_dim, act_dim
    )


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ' ← (1 − τ)·θ' + τ·θ."""
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


def critic_step(agent: Agent, obs, act, reward, mask, next_obs, next_act, args) -> torch.Tensor:
    with torch.no_grad():
        noise = (torch.randn_like(act) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        with bk.autocast(args):
            next_pi = (agent.actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            next_q = agent.critic_target(next_obs, next_pi).min(0).values
        y = critic_target(reward, mask, next_q, next_pi, next_act, args.gamma, args.critic_bc)
    with bk.autocast(args):
        q = agent.critic(obs, act)
    loss = critic_loss(q, y)
    agent.critic_opt.zero_grad(set_to_none=True)
    loss.backward()
    agent.critic_opt.step()
    return loss.detach()


def actor_step(agent: Agent, obs, act, args) -> torch.Tensor:
    """Actor step on the critic after this step's update, and Polyak on both targets: CORL moves
    the actor target toward the actor *before* this step's update (incremental_update on the old
    actor.params), the critic target toward the critic after this step's critic update."""
    polyak_update(agent.actor_target, agent.actor, args.tau)
    with bk.autocast(args):
        pi = agent.actor(obs)
        q_min = agent.critic(obs, pi).min(0).values
    loss = actor_loss(pi, act, q_min, args.actor_bc)
    agent.actor_opt.zero_grad(set_to_none=True)
    loss.backward(inputs=list(agent.actor.parameters()))  # no critic weight gradients
    agent.actor_opt.step()
    polyak_update(agent.critic_target, agent.critic, args.tau)
    return loss.detach()


def update(agent: Agent, batch: torch.Tensor, args: Args, step: int) -> dict:
    """One ReBRAC step (1-based `step`): the critic, then on steps 1, 1 + policy_freq, ... (CORL's
    delayed_updates) the actor and both targets. Returns detached losses (no host sync)."""
    obs, act, reward, mask, next_obs, next_act = bk.split_batch(batch, agent.obs_dim, agent.act_dim)
    losses = {"critic_loss": critic_step(agent, obs, act, reward, mask, next_obs, next_act, args)}
    if (step - 1) % args.policy_freq == 0:
        losses["actor_loss"] = actor_step(agent, obs, act, args)
    return losses


# ===== Training =====
class Run(bk.OfflineRun):
    """One training run: args, info, agent, buffer and, as `out`, the seed's outputs (bk.SeedRun:
    its folder, batch sampler, eval env, TensorBoard and progress)."""

    @property
    def out(self) -> bk.SeedRun:
        return self.seeds[0]

    def save(self) -> dict:
        """The checkpoint and summary.json (with where the BC coefficients came from: the table
        and the dataset whose entry they are, for a -local set the D4RL dataset it follows)."""
        nets = {name: getattr(self.agent, name).state_dict() for name in Agent.STATE}
        source = coefficients_source(self.args)  # Tables 9-10, CORL, the flags, ...
        return bk.save_seed_run(self.out, nets, self.buffer.labels, algo_name(self.args),
                                coefficients_source=source,
                                coefficients_dataset=preset_key(self.info))  # fmt: skip


@torch.no_grad()
def evaluate_and_save(run: Run, step: int, train_seconds: float) -> float:
    """The deterministic policy over --eval-episodes, then the checkpoint."""
    t_eval, b = time.perf_counter(), run.buffer
    policy = functools.partial(run.agent.actor.act, mean=b.obs_mean, std=b.obs_std)
    score = bk.evaluate_seed(run.out, run.info, policy, step)
    bk.record_interval([run.out], step, train_seconds, time.perf_counter() - t_eval)
    run.save()
    return score


def train(run: Run) -> None:
    args, start, rows = run.args, run.out.progress["step"], run.buffer.rows
    bar = bk.progress_bar(args.steps, start, f"{args.env} {algo_name(args)} {args.reward}")
    t0, n0, sps, losses = time.perf_counter(), start, 0.0, {}
    with bar:  # closed (its line ended) also when a check stops the run
        for step in range(start + 1, args.steps + 1):
            idx = torch.randint(len(rows), (args.batch_size,), generator=run.out.gen,
                                device=rows.device)  # fmt: skip
            losses.update(update(run.agent, rows.index_select(0, idx), args, step))
            if step == 1:  # kept in summary.json: same seed -> same first losses
                run.out.progress["first_losses"] = {k: v.item() for k, v in losses.items()}
            if step % args.log_every == 0 or step == args.steps:
                bk.check_finite(losses, step)
                sps = (step - n0) / (time.perf_counter() - t0)
                bk.log_scalars(run.out, step, losses, SPS=sps)
                bar.update(step - bar.n)
                bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
            if step % args.eval_every == 0 or step == args.steps:
                bk.check_finite(losses, step)  # a diverged run writes no checkpoint
                score = evaluate_and_save(run, step, time.perf_counter() - t0)
                bar.set_postfix(SPS=f"{sps:.0f}", score=f"{score:.1f}")
                t0, n0 = time.perf_counter(), step


def start_run(args: Args) -> Run:
    """Resolve flags, claim the run folder, load (or resume) everything and open the outputs."""
    started, args = time.perf_counter(), resolve(args)
    bk.setup_device(args)
    info = offline_data.dataset_info(args.env)
    folder = bk.run_dir(args, algo_name(args))
    ckpts = bk.claim_and_resume([folder], [args], UNCHECKED, "rebrac.py")
    bk.seed_everything(args.seed)
    buffer = load_buffer(args, info, ckpts)
    bk.seed_everything(args.seed)
    agent = make_agent(info.obs_dim, info.act_dim, args)
    gen = torch.Generator(device=args.device).manual_seed(args.seed)
    if ckpts is None:
        progress = bk.new_progress(buffer.labels.label_info)
    else:
        nets = {name: getattr(agent, name) for name in Agent.STATE}
        (progress,) = bk.restore(ckpts, nets, [gen], args.device)
    env = offline_data.make_env(info, seed=args.seed)
    return Run(
        args, info, agent, buffer, [bk.open_seed_run(args, folder, gen, env, progress, started)]
    )


def main(args: Args) -> dict:
    """Train as configured by `args`; return the summary (also written to summary.json)."""
    run = start_run(args)
    finished = bk.finished_summary(run.out)  # --resume of a finished run: read, not written
    train(run)
    bk.close_seed_run(run.out)
    return finished or run.save()


def cli() -> None:
    with bk.one_line_errors("rebrac.py"):
        result = main(tyro.cli(Args))
    keys = ("algo", "env", "reward", "seed", "steps", "normalized_score_avg4")
    print(json.dumps({k: result[k] for k in keys}))


if __name__ == "__main__":
    cli()
