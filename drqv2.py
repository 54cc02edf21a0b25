"""Online IRL on MetaWorld 3 with DrQ-v2: rewards labeled per episode against two expert demos.

The paper's online half (Dong, Omori & Ross 2025, §5.2, App. B, Tables 12-13) follows TemporalOT
(Fu et al. 2024): DrQ-v2 (Yarats et al. 2021) trained from scratch; each finished episode is
labeled against each of 2 scripted-expert demos, the best-matching demo's rewards kept, scaled by
10 / sum|r| of the first episode (App. B.1). --reward oracle is the sparse success flag, --reward
dense MetaWorld's dense reward (a capacity reference). Reading order: Args, the networks, the
losses, `update`, the replay buffer, the run's checkpoints, the training loop, the flags' checks.
online_data.py is the MetaWorld side (tasks, episodes, evaluation, demos, the Labeler).

DEVIATION: the defaults (--obs state --cost-features state) are this project's CPU mode, not
Table 12's pixels with ResNet-50 costs (`--obs pixels --cost-features resnet`); other modes are
tagged in the algo name. The agent, the rewards, evaluation and the run folder's files are in
docs/drqv2.md ("What drqv2.py implements").

Example: python drqv2.py --task button-press-topdown-v3 --reward segMatch --steps 100000
"""

from __future__ import annotations

import dataclasses
import json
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
import online_data
import otirl_min
from online_data import FRAME_STACK, IMAGE, Labeler, MetaWorld, agent_horizon

# Table 12's "Seg-Match" column is `segMatch`: Seg-match smoothed by gaussian_smooth (std 0.5), as
# its header, §5.2's discussion of it and App. B.1 ("for Segment-matching, we apply Gaussian
# smoothing") say; §5.2's one "Segment-window" is read as a slip. `segWindow` is Table 13's
# "segment window size 10", an extra reward outside Table 12: window_reward with (a, b, c) =
# (5, T_e/T, 4), i.e. exactly 10 expert states, [floor(bt) - 5, floor(bt) + 4], around the
# time-aligned one (App. C.2's window; an even size cannot be centred, so one more behind).
REWARDS = (*online_data.TRUE, *otirl_min.ONLINE_REWARDS)


@dataclass
class Args(bk.RunFlags):
    # The run flags (--out, --resume, --device, --track, ...) are bookkeeping.RunFlags's
    # (--log-every counts environment steps here).
    task: str = "button-press-topdown-v3"  # MetaWorld v3 task (the paper's -v2 names are aliases)
    obs: Literal["state", "pixels"] = "state"  # policy input: 39-dim state, or 3 stacked frames
    reward: Literal[REWARDS] = "segMatch"  # a labeler, oracle (success flag) or dense (MetaWorld's)
    cost_features: Literal["state", "state-z", "resnet"] = "state"  # what the labelers compare
    metric: Literal["cosine", "euclidean"] = "cosine"  # the labelers' distance (PAPER: cosine)
    seed: int = 0  # seeds torch, numpy, python and the env resets (not the demos)
    demo_seed: int = 0  # seeds the demos' episodes (PAPER: App. B.2, fixed per task for all seeds)
    steps: int = 1_000_000  # environment steps (the paper's unit; 2 per agent step)
    eval_every: int = 50_000  # environment steps between evaluations (PAPER Table 13: 5e4)
    eval_episodes: int = 10  # deterministic evaluation episodes (PAPER: 10)
    capture_video: bool = False  # write the last evaluation's first episode as a GIF
    demo_dir: str = "data/demos"  # cache of the scripted-expert demos (.npz)
    n_demos: int = 2  # PAPER: 2 expert demos per task
    # Algorithm (PAPER Table 13 / TemporalOT's DrQ-v2)
    batch_size: int = 512
    buffer_size: int = 150_000  # transitions (agent steps)
    nstep: int = 3
    gamma: float = 0.9  # TemporalOT's discount (DrQ-v2's default is 0.99)
    tau: float = 0.005  # Polyak rate of the target critic
    lr: float = 1e-4  # Adam, actor, critic and encoder
    feature_dim: int = 50
    hidden_dim: int | None = None  # width of the actor's and critics' MLPs (None: the preset's)
    preset: Literal["paper", "cpu"] = "paper"  # paper: hidden 1024 (Table 13); cpu: hidden 256
    std_start: float = 0.4  # exploration std, linear in agent steps ...
    std_end: float = 0.0
    std_steps: int = 500_000  # ... over this many agent steps
    # TemporalOT's DrQ-v2 (the paper's App. B): std of the sampled actions in both updates
    update_std: float = 0.1
    std_clip: float = 0.3  # clip of that noise
    random_steps: int = 2000  # agent steps of uniform random actions
    update_after: int = 6000  # agent steps before the first update
    update_every: int = 2  # agent steps per update


# ===== Networks (DrQ-v2) =====
def weight_init(m: nn.Module) -> None:
    """DrQ-v2: orthogonal weights (gain sqrt 2 for convolutions), zero biases."""
    if isinstance(m, nn.Linear | nn.Conv2d):
        gain = nn.init.calculate_gain("relu") if isinstance(m, nn.Conv2d) else 1.0
        nn.init.orthogonal_(m.weight, gain)
        nn.init.zeros_(m.bias)


class Encoder(nn.Module):
    """4 conv layers, 32 channels, 3x3, strides 2, 1, 1, 1, on obs / 255 - 0.5: 84 -> 35."""

    def __init__(self, channels: int):
        super().__init__()
        layers = [nn.Conv2d(channels, 32, 3, stride=2), nn.ReLU()]
        for _ in range(3):
            layers += [nn.Conv2d(32, 32, 3, stride=1), nn.ReLU()]
        self.net = nn.Sequential(*layers)
        self.repr_dim = 32 * 35 * 35

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs / 255.0 - 0.5).flatten(1)


def random_shift(x: torch.Tensor, pad: int = 4) -> torch.Tensor:
    """DrQ-v2's augmentation: replicate-pad by 4, then a random integer shift per sample."""
    n, _, h, w = x.shape
    x = F.pad(x, (pad,) * 4, mode="replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=x.device)[:h]
    base = torch.stack(torch.meshgrid(arange, arange, indexing="xy"), -1)[None].expand(n, h, w, 2)
    shift = torch.randint(0, 2 * pad + 1, (n, 1, 1, 2), device=x.device) * 2.0 / (h + 2 * pad)
    return F.grid_sample(x, base + shift, padding_mode="zeros", align_corners=False)


def trunk(in_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear -> ReLU -> Linear; the ReLUs in place: 7-12% faster updates
    (benchmarks/README.md, "Speed tricks")."""
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(True), nn.Linear(hidden, hidden), nn.ReLU(True)]
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class Actor(nn.Module):
    def __init__(self, repr_dim: int, act_dim: int, feature_dim: int, hidden: int):
        super().__init__()
        self.trunk, self.policy = trunk(repr_dim, feature_dim), mlp(feature_dim, hidden, act_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # the mean action
        return torch.tanh(self.policy(self.trunk(h)))


class Critic(nn.Module):
    def __init__(self, repr_dim: int, act_dim: int, feature_dim: int, hidden: int):
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.q1, self.q2 = (mlp(feature_dim + act_dim, hidden, 1) for _ in range(2))

    def forward(self, h: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.trunk(h), act], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def truncated_normal(mean: torch.Tensor, std: float, clip: float | None) -> torch.Tensor:
    """DrQ-v2's TruncatedNormal sample: mean + clip(N(0, std^2), ±clip), clamped to ±(1 - 1e-6)
    with a straight-through gradient (reparameterised)."""
    eps = torch.randn_like(mean) * std
    eps = eps.clamp(-clip, clip) if clip is not None else eps
    x = mean + eps
    return x - x.detach() + x.detach().clamp(-1.0 + 1e-6, 1.0 - 1e-6)


@dataclass
class Agent:
    encoder: nn.Module  # Encoder, or nn.Identity for states
    actor: Actor
    critic: Critic
    critic_target: Critic
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer  # the critic and the encoder (DrQ-v2)


def make_agent(obs_shape: tuple, act_dim: int, args: Args) -> Agent:
    pixels = args.obs == "pixels"
    encoder = Encoder(obs_shape[0]) if pixels else nn.Identity()
    repr_dim = encoder.repr_dim if pixels else obs_shape[0]
    actor = Actor(repr_dim, act_dim, args.feature_dim, args.hidden_dim)
    critic = Critic(repr_dim, act_dim, args.feature_dim, args.hidden_dim)
    for net in (encoder, actor, critic):
        net.apply(weight_init)
    critic_target = Critic(repr_dim, act_dim, args.feature_dim, args.hidden_dim)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    nets = [m.to(args.device) for m in (encoder, actor, critic, critic_target)]
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    critic_opt = torch.optim.Adam([*critic.parameters(), *encoder.parameters()], lr=args.lr)
    return Agent(*nets, actor_opt, critic_opt)


def exploration_std(args: Args, agent_step: int) -> float:
    """PAPER: App. B (TemporalOT's schedule), linear from std_start to std_end over std_steps
    agent steps."""
    frac = min(agent_step / args.std_steps, 1.0)
    return args.std_start + frac * (args.std_end - args.std_start)


@torch.no_grad()
def act(agent: Agent, obs: np.ndarray, args: Args, agent_step: int | None) -> np.ndarray:
    """The action at agent_step (exploring), or the mean action (agent_step None: evaluation)."""
    mean = agent.actor(agent.encoder(torch.as_tensor(obs, device=args.device)[None].float()))
    if agent_step is None:
        return mean[0].cpu().numpy()
    if agent_step < args.random_steps:  # PAPER: uniform random warm-up
        return np.random.uniform(-1.0, 1.0, mean.shape[1]).astype(np.float32)  # noqa: NPY002
    return truncated_normal(mean, exploration_std(args, agent_step), None)[0].cpu().numpy()


def critic_loss(agent: Agent, h, act, ret, disc, next_h, args: Args) -> torch.Tensor:
    """MSE(Q1, y) + MSE(Q2, y), y = R_n + gamma^n min Q'(s_n, a'), a' smoothed (std 0.1, ±0.3)."""
    with torch.no_grad():
        next_act = truncated_normal(agent.actor(next_h), args.update_std, args.std_clip)
        y = ret + disc * torch.minimum(*agent.critic_target(next_h, next_act))
    q1, q2 = agent.critic(h, act)
    return F.mse_loss(q1, y) + F.mse_loss(q2, y)


def actor_loss(agent: Agent, h, args: Args) -> torch.Tensor:
    """DDPG: -mean min(Q1, Q2)(s, a), a = pi(s) + clip(N(0, 0.1^2), ±0.3).

    PAPER: App. B, TemporalOT's fixed std 0.1 here (its actor update); DrQ-v2 samples this
    action with its exploration schedule instead (std 1.0 -> 0.1 there)."""
    action = truncated_normal(agent.actor(h), args.update_std, args.std_clip)
    return -torch.minimum(*agent.critic(h, action)).mean()


def update(agent: Agent, batch, args: Args) -> dict:
    """One DrQ-v2 update: critic (and encoder), actor on detached features, Polyak."""
    obs, act_, ret, disc, next_obs = (torch.as_tensor(x, device=args.device) for x in batch)
    obs, next_obs = obs.float(), next_obs.float()
    if args.obs == "pixels":
        obs, next_obs = random_shift(obs), random_shift(next_obs)
    h = agent.encoder(obs)
    with torch.no_grad():
        next_h = agent.encoder(next_obs)
    c_loss = critic_loss(agent, h, act_, ret, disc, next_h, args)
    agent.critic_opt.zero_grad(set_to_none=True)
    c_loss.backward()
    agent.critic_opt.step()
    a_loss = actor_loss(agent, h.detach(), args)
    agent.actor_opt.zero_grad(set_to_none=True)
    a_loss.backward(inputs=list(agent.actor.parameters()))  # actor only: 9-11% faster (benchmarks)
    agent.actor_opt.step()
    with torch.no_grad():
        for t, p in zip(agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
            t.lerp_(p, args.tau)
    return {"critic_loss": c_loss.detach(), "actor_loss": a_loss.detach()}


# ===== Replay buffer: fixed-length episodes in a ring =====
class Replay:
    """Whole episodes (all of length T) in a ring of buffer_size // T episodes: observations
    (T + 1 per episode; pixels store single frames, stacked when sampled), actions, rewards."""

    def __init__(self, capacity: int, T: int, obs_shape: tuple, act_dim: int, pixels: bool):
        self.n_max, self.T, self.pixels = max(1, capacity // T), T, pixels
        shape = (3, IMAGE, IMAGE) if pixels else obs_shape
        self.obs = np.zeros((self.n_max, T + 1, *shape), np.uint8 if pixels else np.float32)
        self.act = np.zeros((self.n_max, T, act_dim), np.float32)
        self.rew = np.zeros((self.n_max, T), np.float32)
        self.n, self.next = 0, 0  # episodes stored, slot of the next one

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray) -> None:
        """One finished episode: obs (T + 1, ...) (pixels: the newest frame of each stack)."""
        self.obs[self.next], self.act[self.next], self.rew[self.next] = obs, act, rew
        self.next, self.n = (self.next + 1) % self.n_max, min(self.n + 1, self.n_max)

    def stacked(self, ep: np.ndarray, t: np.ndarray) -> np.ndarray:
        if not self.pixels:
            return self.obs[ep, t]
        ts = [np.maximum(t - k, 0) for k in reversed(range(FRAME_STACK))]  # the reset frame repeats
        return np.concatenate([self.obs[ep, s] for s in ts], axis=1)

    def sample(self, rng: np.random.Generator, batch: int, nstep: int, gamma: float):
        """obs, action, n-step return, discount gamma^n, next obs (DrQ-v2's n-step sample)."""
        ep = rng.integers(self.n, size=batch)
        t = rng.integers(self.T - nstep + 1, size=batch)
        ret = sum(gamma**k * self.rew[ep, t + k] for k in range(nstep))
        disc = np.full(batch, gamma**nstep, np.float32)
        return self.stacked(ep, t), self.act[ep, t], ret, disc, self.stacked(ep, t + nstep)

    def state_dict(self) -> dict:
        arrays = {k: getattr(self, k)[: self.n] for k in ("obs", "act", "rew")}
        return arrays | {"n": np.array(self.n), "next": np.array(self.next)}

    def load(self, z, name: str) -> None:
        """A saved state_dict, refused (ValueError naming `name`) unless its shapes are this
        buffer's: n episodes of obs (T + 1, ...), actions and rewards (T, ...), n <= capacity."""
        n, arrays = int(z["n"]), {k: np.asarray(z[k]) for k in ("obs", "act", "rew")}
        for k, a in arrays.items():
            want = (n, *getattr(self, k).shape[1:])
            if a.shape != want or not 0 <= n <= self.n_max or not 0 <= int(z["next"]) < self.n_max:
                raise ValueError(f"{name}: {k} has shape {a.shape}, expected {want} (n = {n}); "
                                 "start again with --overwrite")  # fmt: skip
        self.obs[:n], self.act[:n], self.rew[:n] = arrays["obs"], arrays["act"], arrays["rew"]
        self.n, self.next = n, int(z["next"])


# ===== The run: its state, checkpoints and summary =====
TIMES = ("wall_train", "update_seconds", "label_seconds", "eval_seconds")  # in progress, seconds


@dataclass
class Run:
    args: Args
    env: MetaWorld
    eval_env: MetaWorld
    agent: Agent
    replay: Replay
    labeler: Labeler
    rng: np.random.Generator  # the replay sampler
    writer: SummaryWriter
    progress: dict  # counts, TIMES, evaluation history: saved in the checkpoint
    dir: Path
    demos_hash: str  # of the demos the rewards are labeled against (kept in the checkpoint)
    reference: dict  # the progress scale's ends: random and expert dense return (online_data)


def new_progress(args: Args) -> dict:
    progress = dict.fromkeys(("agent_steps", "env_steps", "episodes", "updates"), 0)
    return progress | dict.fromkeys(TIMES, 0.0) | {"history": [], "next_eval": args.eval_every}


def save_checkpoint(run: Run) -> Path:
    """replay_<env step>.npz, then checkpoint.pt naming it and its content hash (checked on
    resume), then the older replays go: a kill at any point leaves a checkpoint whose replay file
    is there. Returns the replay file."""
    replay = f"replay_{run.progress['env_steps']}.npz"
    # The replay's hash lives in the checkpoint, written after it: no kill leaves them apart.
    replay_hash = bk.save_arrays(run.dir / replay, run.replay.state_dict())
    state = {name: module.state_dict() for name, module in vars(run.agent).items()}
    rng = bk.rng_state(run.args.device) | {"sampler": json.dumps(run.rng.bit_generator.state)}
    state |= {"rng": rng, "progress": run.progress, "scale": run.labeler.scale, "replay": replay}
    state |= {"replay_sha256": replay_hash}
    bk.save_checkpoint(run.dir, state | {"data_hash": run.demos_hash}, run.args)
    for old in set(run.dir.glob("replay_*.npz")) - {run.dir / replay}:
        old.unlink()
    return run.dir / replay


def resumed_replay(ckpt: dict, run_dir: Path, demos_hash: str) -> dict:
    """The replay buffer a checkpoint names, once its demos are checked to be these ones."""
    path = run_dir / bk.CHECKPOINT
    if "replay" not in ckpt:
        raise bk.UsageError(
            f"{path} was written by a drqv2.py before the replay file was versioned (replay.npz "
            "may be newer than it): it cannot resume exactly; start again with --overwrite"
        )
    bk.check_data_hash(ckpt, demos_hash, path, "the demos differ")
    what, fix = f"replay buffer of {path}", "start again with --overwrite"
    recorded = [ckpt["replay_sha256"]] if "replay_sha256" in ckpt else None  # None: unchecked
    bk.check_hash(run_dir / ckpt["replay"], what, fix, recorded, "drqv2.py")
    with bk.data_errors():
        return online_data.load_npz(run_dir / ckpt["replay"], what, fix)


def summary(run: Run) -> dict:
    """summary.json: success x100 per evaluation (PAPER: avg4 of the last four), the task's own
    progress at each evaluation (dense return, and its 0-100 scale from random to the expert's),
    speeds and times."""
    args, p, hist = run.args, run.progress, run.progress["history"]
    scores = [{"step": h["step"], "normalized_score": 100.0 * h["success_rate"]} for h in hist]
    per_second = lambda n, s: p[n] / p[s] if p[s] else None  # noqa: E731
    done = bk.summary(
        args, algo=algo_name(args), env=args.task, reward=args.reward, seed=args.seed,
        steps=p["env_steps"], total_steps=args.steps, scores=scores,
        task=args.task, obs=args.obs, cost_features=args.cost_features, evaluations=hist,
        env_steps_per_second=per_second("env_steps", "wall_train"),
        updates_per_second=per_second("updates", "update_seconds"),
        seconds={k: p[k] for k in TIMES}, reward_scale=run.labeler.scale,
        replay_mb=p.get("replay_mb"), dense_reference=run.reference,
    )  # fmt: skip
    return done | {"success_rate_avg4": done["normalized_score_avg4"]}  # the same, x100


# ===== Training =====
def start_run(args: Args) -> Run:
    args = resolve(args)
    bk.setup_device(args)
    run_dir = bk.run_folder(args.out, args.task, algo_name(args), args.reward, args.seed)
    ckpt = bk.claim_and_resume(run_dir, args, UNCHECKED, "drqv2.py")
    resnet, pixels = args.cost_features == "resnet", args.obs == "pixels"
    with bk.data_errors():
        demos = online_data.labeler_demos(args)
    demos_hash = online_data.demos_hash(demos)
    with bk.data_errors():
        reference = online_data.dense_reference(args.task, args.demo_seed, args.demo_dir)
    replay_state = None if ckpt is None else resumed_replay(ckpt, run_dir, demos_hash)
    env = MetaWorld(args.task, pixels, resnet)
    eval_env = MetaWorld(args.task, pixels, resnet, video=args.capture_video)
    obs, _ = env.reset(0)
    T, act_dim = agent_horizon(args.task), env.env.action_space.shape[0]
    # Seeded here, after the demos (cached or collected) and the envs (whose construction draws
    # from np.random), so that the same seed gives the same run either way.
    bk.seed_everything(args.seed)
    agent = make_agent(obs.shape, act_dim, args)
    replay = Replay(args.buffer_size, T, obs.shape, act_dim, pixels)
    with bk.data_errors():  # after the agent: ResNet-50's construction draws from torch's RNG
        labeler = Labeler(args, demos)
    rng = np.random.default_rng(args.seed)
    progress = new_progress(args)
    if ckpt is not None:
        for name, module in vars(agent).items():
            module.load_state_dict(ckpt[name])
        with bk.data_errors():
            replay.load(replay_state, f"the replay buffer {run_dir / ckpt['replay']}")
        labeler.scale, progress = ckpt["scale"], ckpt["progress"]
        rng.bit_generator.state = json.loads(ckpt["rng"]["sampler"])
        bk.set_rng_state(ckpt["rng"], args.device)
    writer = bk.open_writer(run_dir, args, progress["env_steps"])
    return Run(args, env, eval_env, agent, replay, labeler, rng, writer, progress, run_dir,
               demos_hash, reference)  # fmt: skip


def train_episode(run: Run) -> None:
    """Collect one episode, label it, store it, and take this episode's updates."""
    args, p, agent_step = run.args, run.progress, run.progress["agent_steps"]
    seed = online_data.seed_of(args.seed, p["episodes"])
    policy = lambda obs, t: act(run.agent, obs, args, agent_step + t)  # noqa: E731
    episode = online_data.run_episode(run.env, policy, seed)
    t0 = time.perf_counter()
    rewards = run.labeler(episode["next"], episode["succ"], episode["dense"])
    p["label_seconds"] += time.perf_counter() - t0
    run.replay.add(episode["obs"], episode["act"], rewards)
    T, t0 = len(episode["act"]), time.perf_counter()
    # DEVIATION: the updates due during an episode run when it ends (its rewards exist only then);
    # TemporalOT interleaves them with the episode's steps, on the same earlier data.
    losses = None
    for step in range(agent_step + 1, agent_step + T + 1):  # one per update_every agent steps
        if step > args.update_after and step % args.update_every == 0:
            batch = run.replay.sample(run.rng, args.batch_size, args.nstep, args.gamma)
            losses = update(run.agent, batch, args)
            p["updates"] += 1
    if losses is not None:  # the episode's last update
        p["last_losses"] = {name: v.item() for name, v in losses.items()}
    p["update_seconds"] += time.perf_counter() - t0
    p["episodes"] += 1
    p["agent_steps"] += T
    p["env_steps"] += run.env.t
    # The task's own progress per training episode, beside the labeled return it trained on
    # (kept in the checkpoint's progress: the replay holds states, not MetaWorld's reward).
    p.setdefault("episode_dense_returns", []).append(float(episode["dense"].sum()))
    bk.log_scalars(run.writer, p["env_steps"], {}, episode_return=float(rewards.sum()),
                   episode_dense_return=float(episode["dense"].sum()),
                   episode_success=float(episode["success"]))  # fmt: skip


def evaluate_and_save(run: Run) -> float:
    args, p, step = run.args, run.progress, run.progress["env_steps"]
    gif = run.dir / f"eval_{step}.gif" if args.capture_video and step >= args.steps else None
    t0 = time.perf_counter()
    policy = lambda obs, t: act(run.agent, obs, args, None)  # noqa: E731  (PAPER: deterministic)
    labeled = run.labeler.scale is not None or args.reward in online_data.TRUE
    result = online_data.evaluate(run.eval_env, policy, args.eval_episodes, args.seed, step, gif,
                                  run.labeler if labeled else None, run.reference)  # fmt: skip
    p["eval_seconds"] += time.perf_counter() - t0
    p["history"].append(result)
    p["next_eval"] += args.eval_every
    for name in ("success_rate", "dense_return", "progress", "success_steps", "labeled_return"):
        if name in result:
            run.writer.add_scalar(f"eval/{name}", result[name], step)
    replay_file = save_checkpoint(run)
    p["replay_mb"] = round(replay_file.stat().st_size / 2**20, 2)
    bk.write_summary(run.dir, summary(run))
    return result["success_rate"]


def train(run: Run) -> dict:
    args, p, writer = run.args, run.progress, run.writer
    bar = bk.progress_bar(args.steps, p["env_steps"], f"{args.task} {args.reward}")
    while p["env_steps"] < args.steps:
        t0, before = time.perf_counter(), p["env_steps"]
        train_episode(run)
        p["wall_train"] += time.perf_counter() - t0
        step, losses = p["env_steps"], p.get("last_losses", {})
        if step // args.log_every > before // args.log_every:  # the last update's losses, ...
            bk.check_finite(losses, step)  # (a non-finite one stops the run)
            std = exploration_std(args, p["agent_steps"])  # SPS: env steps/s
            bk.log_scalars(writer, step, losses, SPS=step / p["wall_train"], exploration_std=std)
        bar.update(step - bar.n)
        if step >= p["next_eval"] or step >= args.steps:
            bar.set_postfix(success=f"{evaluate_and_save(run):.2f}")
    bar.close()
    return summary(run)


def main(args: Args) -> dict:
    run = start_run(args)
    try:
        return train(run)
    finally:
        bk.close_writer(run.writer, run.args)
        run.env.close()
        run.eval_env.close()


def cli() -> None:
    with bk.one_line_errors("drqv2.py"):
        result = main(tyro.cli(Args))
    keys = ("algo", "task", "reward", "seed", "steps", "success_rate_avg4")
    print(json.dumps({k: result[k] for k in keys}))


# ===== Flags: the preset and the checks =====
# DEVIATION: --preset cpu narrows the MLPs from Table 13's 1024 to 256 units, everything else
# the paper's: the 1024-wide critic update is GEMM-bound at 282 ms on an AMD EPYC core (about
# 14 env steps/s, 20 h per 1M-step run), the 256-wide one ~7x faster (benchmarks/drqv2_speed.py),
# so a CPU reaches the paper's 1M env steps. Its runs are tagged -h256: a separate experiment.
HIDDEN = {"paper": 1024, "cpu": 256}


def algo_name(args: Args) -> str:
    """drqv2, tagged -pixels, -resnet / -z (--cost-features) and -euclidean outside the default
    state mode, and -h<width> with --preset cpu (each another experiment; another --hidden-dim
    alone is recorded in the config)."""
    pixels = "-pixels" if args.obs == "pixels" else ""
    costs = {"state": "", "state-z": "-z", "resnet": "-resnet"}[args.cost_features]
    name = f"drqv2{pixels}{costs}" + ("-euclidean" if args.metric == "euclidean" else "")
    if args.preset == "cpu":
        name += f"-h{HIDDEN['cpu'] if args.hidden_dim is None else args.hidden_dim}"
    return name


_AT_LEAST_1 = "steps eval_every eval_episodes n_demos batch_size buffer_size"
CHECKS = {  # flag: (what it must be, the test); NaN fails every test
    **bk.RUN_CHECKS,
    **dict.fromkeys(_AT_LEAST_1.split(), bk.AT_LEAST_1),
    **dict.fromkeys("nstep feature_dim hidden_dim update_every std_steps".split(), bk.AT_LEAST_1),
    **dict.fromkeys("seed demo_seed".split(), bk.SEED),
    **dict.fromkeys("random_steps update_after".split(), bk.NON_NEGATIVE),
    **dict.fromkeys("std_start std_end update_std std_clip".split(), bk.NON_NEGATIVE),
    "gamma": ("in [0, 1)", lambda v: 0 <= v < 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
    "lr": bk.POSITIVE,
}
UNCHECKED = {"capture_video", "demo_dir"}  # with bookkeeping's: resuming may change these


def resolve(args: Args) -> Args:
    """Check every flag; the paper's -v2 task names become MetaWorld 3's -v3 ones."""
    with bk.data_errors():  # online_data's: unknown task, corrupt file, no ResNet-50 weights
        args = dataclasses.replace(args, task=online_data.v3_task(args.task))
    if args.hidden_dim is None:
        args = dataclasses.replace(args, hidden_dim=HIDDEN[args.preset])
    bk.check_flags(args, CHECKS)
    if args.nstep > (horizon := agent_horizon(args.task)):
        raise bk.UsageError(f"--nstep must be <= {horizon} (the episode), got {args.nstep}")
    if args.reward in online_data.TRUE and (args.cost_features, args.metric) != ("state", "cosine"):
        raise bk.UsageError(
            f"--cost-features and --metric are the labelers', not --reward {args.reward}'s"
        )
    for flag in ("out", "demo_dir"):  # the first existing folder on the way must be a folder
        path = Path(getattr(args, flag))
        there = next(p for p in (path, *path.parents) if p.exists())
        if not there.is_dir():
            raise bk.UsageError(
                f"--{flag.replace('_', '-')} {path}: {there} is a file, not a folder"
            )
    frames = args.cost_features == "resnet"
    demos = online_data.demo_path(args.demo_dir, args.task, args.n_demos, args.demo_seed, frames)
    if args.reward != "oracle" and not demos.exists():  # collected now, cached there
        bk.check_writable(Path(args.demo_dir), "--demo-dir")
    bk.check_tracking(args)
    if args.obs == "pixels" or args.cost_features == "resnet" or args.capture_video:
        bk.check_mujoco_gl()  # a value MuJoCo refuses is said as such first
        with bk.data_errors():  # MUJOCO_GL must render frames (its GL library installed)
            online_data.check_rendering()
    return args


if __name__ == "__main__":
    cli()
