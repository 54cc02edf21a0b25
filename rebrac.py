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
the ReBRAC repo's tuned per-dataset β_a instead. The tables are rebrac_presets.py's; App. A.3's
tuning grid is rebrac_grid.py, a driver that imports this file.

Outputs in <out>/<env>__<algo>__<reward>__<seed>/ (algo: rebrac, rebrac-tuned, td3bc or
td3bc-tuned), as iql.py's; --resume ends bitwise equal to an uninterrupted run.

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
import otirl_min
import rebrac_presets as presets
from otirl_min import REWARDS

SCRIPT = "rebrac.py"


@dataclass
class Args(offline_data.OfflineFlags, bk.RunFlags):
    # Inherited: --env, --dataset, --reward, --seed, --steps, --eval-* (offline_data.OfflineFlags)
    # and --out, --resume, --overwrite, --device, --threads, --track, ... (bookkeeping.RunFlags)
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
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16: autocast matmuls (evidence: docs/iql.md)


# ===== Data: the dataset, labeled by the IRL reward =====
def load_buffer(args: Args, info: offline_data.DatasetInfo, ckpt: dict | None = None):
    """PAPER: §5.1, the dataset with its rewards replaced by --reward's labels (on resume: the
    rewards the checkpoint trained on), as rows [obs, act, reward, mask, next_obs, next_act]."""
    with bk.data_errors((ValueError, FileNotFoundError)):  # a bad file is one line
        data = offline_data.load_dataset(args.env, args.dataset)
        if ckpt is not None:
            rewards, label_info = offline_data.saved_rewards(ckpt, data), None
        else:
            rewards, label_info = otirl_min.relabel(data, args.reward, info.domain, args.n_experts,
                                                    args.metric, name=info.name,
                                                    start_xy=info.start_xy)  # fmt: skip
        if ckpt is None and args.reward == "oracle":
            # PAPER: the ReBRAC oracle is ReBRAC's own setup (CORL): the dataset's rewards, AntMaze
            # x100 (normalize_reward), not IQL's 1000 / (max - min return) scaling.
            rewards = (data["rewards"] * args.reward_scale).astype(np.float32)
            label_info.update(scale=args.reward_scale, bias=0.0)
    # DEVIATION: on D4RL's AntMaze files the transitions dropped as episode ends are those where
    # infos/goal changes (OTR's timeout fix, offline_data.load_dataset), the same episodes the
    # labelers see; CORL's ReBRAC drops the ones its `timeouts` flag, so a few transitions differ.
    buffer = offline_data.pack_buffer(data, rewards, label_info, args.normalize_states,
                                      args.device, extra=(data["next_actions"],))  # fmt: skip
    if ckpt is not None:  # resume on the data the checkpoint was trained on only
        bk.check_data_hash(ckpt, buffer.data_hash, "the checkpoint")
    return buffer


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
        for layer in self.layers[:-1]:  # ReLUs in place: ~5% faster (benchmarks/README.md)
            x = layer(x).relu_()
        return torch.tanh(self.layers[-1](x)).float()  # float32 also under bf16 autocast

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None])[0].cpu().numpy()


def critic_mlp(in_dim: int, hidden: int, n_layers: int, layer_norm: bool) -> nn.Sequential:
    """n_layers x [Linear -> ReLU -> LayerNorm] -> Linear(1); LayerNorm eps 1e-6 as Flax's."""
    layers, d = [], in_dim
    for _ in range(n_layers):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]  # in place: see Actor.forward
        layers += [nn.LayerNorm(hidden, eps=1e-6)] if layer_norm else []
        d = hidden
    net = nn.Sequential(*layers, nn.Linear(d, 1))
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for k, lin in enumerate(linears):
        edac_init_(lin.weight, lin.bias, lin.in_features, 3e-3 if k == n_layers else None)
    return net


class TwinCritic(nn.Module):
    """Two critics on [s, a]: (obs, act) -> (2, B), as Flax's vmapped pair. Two modules, not one
    batched-matmul ensemble as iql.py: faster at batch 1024 (docs/rebrac.md, "Update speed")."""

    def __init__(self, in_dim: int, hidden: int, n_layers: int, layer_norm: bool):
        super().__init__()
        self.qs = nn.ModuleList(critic_mlp(in_dim, hidden, n_layers, layer_norm) for _ in range(2))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs]).float()  # as Actor.forward


# ===== Losses (pure) =====
def bc_penalty(action: torch.Tensor, data_action: torch.Tensor) -> torch.Tensor:
    """PAPER: Σ over action dimensions of the squared difference (not a mean)."""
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


def autocast(args: Args):
    """--precision bf16: the matmuls in bfloat16 (native on AMX / AVX512-BF16 CPUs), with float32
    master weights, outputs, losses and Adam; fp32: a no-op context."""
    bf16 = args.precision == "bf16"
    return torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=bf16)


def critic_step(agent: Agent, obs, act, reward, mask, next_obs, next_act, args) -> torch.Tensor:
    with torch.no_grad():
        noise = (torch.randn_like(act) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        with autocast(args):
            next_pi = (agent.actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            next_q = agent.critic_target(next_obs, next_pi).min(0).values
        y = critic_target(reward, mask, next_q, next_pi, next_act, args.gamma, args.critic_bc)
    with autocast(args):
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
    with autocast(args):
        pi = agent.actor(obs)
        q_min = agent.critic(obs, pi).min(0).values
    loss = actor_loss(pi, act, q_min, args.actor_bc)
    agent.actor_opt.zero_grad(set_to_none=True)
    # Into the actor's weights only: ~5% faster updates (benchmarks/README.md, "Speed tricks").
    loss.backward(inputs=list(agent.actor.parameters()))
    agent.actor_opt.step()
    polyak_update(agent.critic_target, agent.critic, args.tau)
    return loss.detach()


def update(agent: Agent, batch: torch.Tensor, args: Args, step: int) -> dict:
    """One ReBRAC step (1-based `step`): the critic, then on steps 1, 1 + policy_freq, ... (CORL's
    delayed_updates) the actor and both targets. Returns detached losses (no host sync)."""
    obs, act, reward, mask, next_obs, next_act = offline_data.split_batch(
        batch, agent.obs_dim, agent.act_dim
    )
    losses = {"critic_loss": critic_step(agent, obs, act, reward, mask, next_obs, next_act, args)}
    if (step - 1) % args.policy_freq == 0:
        losses["actor_loss"] = actor_step(agent, obs, act, args)
    return losses


# ===== Training: one run folder =====
def summary(args: Args, progress: dict, info: offline_data.DatasetInfo, source: str) -> dict:
    """summary.json: scores per evaluation, avg4, where the BC coefficients came from (the table
    and the dataset whose entry they are: for a -local set the D4RL dataset it follows), times."""
    p, scores = progress, progress["history"]
    return bk.summary(
        args, algo=algo_name(args), env=args.env, reward=args.reward, seed=args.seed,
        steps=p["step"], total_steps=args.steps, scores=scores,
        normalized_score_last=scores[-1]["normalized_score"] if scores else None,
        coefficients_source=source, coefficients_dataset=presets.preset_key(info),
        labeling_seconds=p["labeling_seconds"], **bk.run_times(p),
        label_info=json.loads(p["label_info"]),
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
    return offline_data.evaluate_score(info, env, policy, args.eval_episodes, (args.seed, step),
                                       args.eval_max_steps)  # fmt: skip


def main(args: Args) -> dict:
    """Train as configured by `args`; return the summary (also written to summary.json)."""
    started, args = time.perf_counter(), resolve(args)
    bk.setup_device(args, args.deterministic)
    info = offline_data.dataset_info(args.env)
    folder = bk.run_folder(args.out, args.env, algo_name(args), args.reward, args.seed)
    ckpt = bk.claim_and_resume(folder, args, UNCHECKED, SCRIPT)
    bk.seed_everything(args.seed)
    buffer = load_buffer(args, info, ckpt)
    bk.seed_everything(args.seed)
    agent = make_agent(info.obs_dim, info.act_dim, args)
    gen = torch.Generator(device=args.device).manual_seed(args.seed)  # the batch sampler
    if ckpt is None:
        progress = bk.new_progress(
            labeling_seconds=buffer.label_info["labeling_seconds"],
            label_info=json.dumps(buffer.label_info, default=bk.jsonable),
        )
    else:
        for name in Agent.STATE:
            getattr(agent, name).load_state_dict(ckpt[name])
        bk.set_rng_state(ckpt["rng"], args.device, gen)
        progress = ckpt["progress"]
    source = presets.coefficients_source(args, info)
    done = bk.finished_summary(folder, progress["step"], args.steps)
    if done is not None:  # --resume of a finished run: its summary is read, nothing written
        return done
    start, wall_before, rows = progress["step"], progress["wall_seconds"], buffer.rows
    env, writer = offline_data.make_env(info, seed=args.seed), bk.open_writer(folder, args, start)
    bar = bk.progress_bar(args.steps, start, f"{args.env} {algo_name(args)} {args.reward}")
    t0, n0, sps, losses = time.perf_counter(), start, 0.0, {}
    with bar:  # closed (its line ended) also when a check stops the run
        for step in range(start + 1, args.steps + 1):
            idx = torch.randint(len(rows), (args.batch_size,), generator=gen, device=rows.device)
            # the actor's loss comes every policy_freq steps: the last one stays in `losses`
            losses.update(update(agent, rows.index_select(0, idx), args, step))
            if step == 1:  # kept in summary.json: same seed -> same first losses
                progress["first_losses"] = {k: v.item() for k, v in losses.items()}
            if step % args.log_every == 0 or step == args.steps:
                bk.check_finite(losses, step)
                sps = (step - n0) / (time.perf_counter() - t0)
                bk.log_scalars(writer, step, losses, SPS=sps)
                bar.update(step - bar.n)
                bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
            if step % args.eval_every == 0 or step == args.steps:
                bk.check_finite(losses, step)  # a diverged run writes no checkpoint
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
                bk.write_summary(folder, summary(args, progress, info, source))
                bar.set_postfix(SPS=f"{sps:.0f}", score=f"{score:.1f}")
                t0, n0 = time.perf_counter(), step
    bk.close_writer(writer, args)
    env.close()
    if start == args.steps:  # a run resumed at its end whose summary.json was lost
        bk.write_summary(folder, summary(args, progress, info, source))
    return summary(args, progress, info, source)


def cli() -> None:
    with bk.one_line_errors(SCRIPT):
        result = main(tyro.cli(Args))
    keys = ("algo", "env", "reward", "seed", "steps", "normalized_score_avg4")
    print(json.dumps({k: result[k] for k in keys}))


# ===== Flags: the preset's values and the checks =====
AT_LEAST_1 = ["batch_size", "hidden_dim", "n_layers", "policy_freq"]
CHECKS = {
    **bk.RUN_CHECKS,
    **dict.fromkeys([*offline_data.COUNT_FLAGS, *AT_LEAST_1], bk.AT_LEAST_1),
    "seed": bk.SEED,
    **dict.fromkeys(["actor_lr", "critic_lr", "reward_scale"], bk.POSITIVE),
    **dict.fromkeys(["actor_bc", "critic_bc", "policy_noise", "noise_clip"], bk.NON_NEGATIVE),
    "gamma": ("in [0, 1)", lambda v: 0 <= v < 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
}
UNCHECKED = {"dataset"}  # with bookkeeping's: resuming may change these


def algo_name(args: Args) -> str:
    tuned = "-tuned" if args.preset == "tuned" else ""
    return ("td3bc" if args.td3bc else "rebrac") + tuned


def resolve(args: Args) -> Args:
    """Fill every None hyperparameter from the preset (rebrac_presets.py), then check all."""
    bk.check_choice("reward", args.reward, REWARDS)
    with bk.data_errors():  # an unknown dataset id; no coefficients for it
        info = offline_data.dataset_info(args.env)
        preset, source = presets.preset(args, info)
    filled = {k: v for k, v in preset.items() if getattr(args, k) is None}
    args = dataclasses.replace(args, **filled)
    bk.check_flags(args, CHECKS)
    bk.check_tracking(args)
    if source == presets.FALLBACK:
        print(
            f"rebrac.py: Tables 9-10 have no {args.reward} entry for {presets.preset_key(info)}: "
            f"CORL's coefficients (actor_bc {args.actor_bc:g}, critic_bc {args.critic_bc:g}) with "
            f"the tuned preset's batch {args.batch_size}, γ {args.gamma:g}, lr "
            f"{args.actor_lr:g}/{args.critic_lr:g}",
            file=sys.stderr,
        )
    return args


if __name__ == "__main__":
    cli()
