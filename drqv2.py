"""Online IRL on MetaWorld 3 with DrQ-v2: rewards labeled per episode against two expert demos.

The paper's online half (Dong, Omori & Ross 2025, §5.2, App. B, Tables 12-13) follows TemporalOT
(Fu et al. 2024): DrQ-v2 (Yarats et al. 2021) trained from scratch, each finished episode labeled
against each of 2 scripted-expert demos and the best-matching demo's rewards kept
(otirl_min.online_episode_rewards), scaled by 10 / sum|r| of the first episode (App. B.1).

- Env (TemporalOT's setup, ANCHOR_FACTS §2.3): goal-observable MetaWorld v3 task, object and goal
  positions randomised per reset, horizon 125 raw steps (175 for basketball and lever-pull),
  action repeat 2 (63 / 88 agent steps), success = the success flag at the final step; pixels:
  84x84 RGB from TemporalOT's camera per task (corner images flipped upright), frame stack 3.
- Agent (DrQ-v2 as TemporalOT ran it, ALGO_FACTS §4): --obs pixels: 4 x 32 conv encoder with
  random-shift augmentation (pad 4); --obs state: the 39-dim state, no encoder (TemporalOT's
  default policy input). Trunk Linear -> LayerNorm -> Tanh to 50, actor and twin critics 1024
  wide, 3-step returns, gamma 0.9, tau 0.005, lr 1e-4, batch 512, buffer 1.5e5, truncated-normal
  exploration with std linear 0.4 -> 0 over 500k agent steps (acting only), a fixed std 0.1
  clipped at 0.3 for the sampled actions of both updates (the critic target's and the actor
  loss's; DrQ-v2 uses its exploration schedule in all three places), 2000 random agent steps,
  updates from agent step 6000 on, one per 2 agent steps.
- Tasks: MetaWorld 3.1's v3 envs; the paper's -v2 names are aliases in name only (TemporalOT ran
  its vendored MetaWorld v2 envs, and its own basketball-v3). The reset ranges are TemporalOT's:
  basketball's basket x is narrowed to TemporalOT's [-0.025, 0.025] here (MetaWorld 3.1 draws it
  in [-0.1, 0.1]); door-open-v3's ranges, goal offset and success test equal MetaWorld v2's. What
  still differs: MetaWorld 3's MuJoCo 3 physics and assets and its V3 scripted policies.
- Demos: 2 per task, collected once with --demo-seed (default 0, the same for every training
  seed: PAPER App. B.2 fixes the demos per task, TemporalOT loads one demo file for all seeds).
- Evaluation: every --eval-every environment steps (PAPER Table 13: "every 5e4 steps", listed
  beside "total environment steps 1e6", so env steps: 20 evaluations per run) x 10 episodes.
  TemporalOT evaluates every 10k agent steps (20k env steps) x 100 episodes.
- Rewards: the reward of transition t is labeled from the state *after* the step (TemporalOT's
  convention: agent state t+1 against expert state t). --reward oracle: MetaWorld's sparse
  success flag. Costs on --cost-features state (39 dims, the goal zeroed as TemporalOT recorded
  demo states) or frozen ImageNet ResNet-50 features of 224x224 frames (needs torchvision and its
  weights on disk).
- DEVIATION: the defaults (--obs state --cost-features state) are this project's CPU mode, not
  the paper's Table 12 experiment (PAPER App. B.2, Table 13: pixels, costs on ResNet-50 features
  of the frames): a pixel update takes seconds on this CPU and no pretrained weights can be
  fetched here. `--obs pixels --cost-features resnet` is the paper's setup. Runs of other modes
  are tagged in their algo name (drqv2-pixels, drqv2-resnet, drqv2-pixels-resnet; algo_name), so
  their folders and table cells never mix with the state runs.

Outputs in <out>/<task>__<algo>__<reward>__<seed>/ (algo: drqv2, or tagged as above):
TensorBoard events, summary.json, checkpoint.pt and replay.npz (compressed replay buffer),
written at every evaluation, at an episode boundary; --resume continues exactly from there.

Example: python drqv2.py --task button-press-topdown-v3 --reward segMatch --steps 100000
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
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import otirl_min

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (before mujoco is imported)
# Table 12's "Seg-Match" column is `segMatch`: Seg-match smoothed by gaussian_smooth (std 0.5), as
# its header, §5.2's discussion of it and App. B.1 ("for Segment-matching, we apply Gaussian
# smoothing") say; §5.2's one "Segment-window" is read as a slip. `segWindow` is Table 13's
# "segment window size 10", an extra reward outside Table 12: window_reward with (a, b, c) =
# (5, T_e/T, 4), i.e. exactly 10 expert states, [floor(bt) - 5, floor(bt) + 4], around the
# time-aligned one (App. C.2's window; an even size cannot be centred, so one more behind).
REWARDS = ("oracle", "ot", "temporalOT", "segMatch", "segWindow", "minDist")
# task -> (raw-step horizon, camera); PAPER/TemporalOT: 175 steps for basketball and lever-pull,
# corner3 for door-open, push, window-open, corner4 for lever-pull, corner for the others.
TASKS = {
    "window-open-v3": (125, "corner3"),
    "door-open-v3": (125, "corner3"),
    "door-lock-v3": (125, "corner"),
    "push-v3": (125, "corner3"),
    "stick-push-v3": (125, "corner"),
    "basketball-v3": (175, "corner"),  # basket x narrowed to TemporalOT's (MetaWorld.__init__)
    "button-press-topdown-v3": (125, "corner"),
    "hand-insert-v3": (125, "corner"),
    "lever-pull-v3": (175, "corner4"),
}
ACTION_REPEAT, FRAME_STACK, IMAGE = 2, 3, 84
GOAL_DIMS = slice(36, 39)  # the goal position in MetaWorld's 39-dim goal-observable state
# PAPER/TemporalOT: its custom basketball-v3 draws the basket (goal) x in [-0.025, 0.025];
# MetaWorld 3.1's draws it in [-0.1, 0.1].
BASKETBALL_GOAL_X = 0.025


def algo_name(args: Args) -> str:
    """drqv2, tagged -pixels / -resnet where the run is not the default state mode: the modes are
    different experiments, so they get their own folders and table cells."""
    pixels = "-pixels" if args.obs == "pixels" else ""
    return f"drqv2{pixels}" + ("-resnet" if args.cost_features == "resnet" else "")


@dataclass
class Args:
    task: str = "button-press-topdown-v3"  # MetaWorld v3 task (the paper's -v2 names are aliases)
    obs: Literal["state", "pixels"] = "state"  # policy input: 39-dim state, or 3 stacked frames
    reward: Literal["oracle", "ot", "temporalOT", "segMatch", "segWindow", "minDist"] = "segMatch"
    cost_features: Literal["state", "resnet"] = "state"  # what the labelers compare
    seed: int = 0  # seeds torch, numpy, python and the env resets (not the demos)
    demo_seed: int = 0  # seeds the demos' episodes: PAPER, fixed per task for every --seed
    steps: int = 1_000_000  # environment steps (the paper's unit; 2 per agent step)
    eval_every: int = 50_000  # environment steps between evaluations (PAPER Table 13: 5e4)
    eval_episodes: int = 10  # deterministic evaluation episodes (PAPER: 10)
    out: str = "results"  # the run writes <out>/<task>__drqv2__<reward>__<seed>/
    resume: bool = False  # continue from the run's checkpoint and replay buffer
    threads: int = 1  # torch CPU threads
    device: str = "cpu"  # torch device
    capture_video: bool = False  # write the last evaluation's first episode as a GIF
    demo_dir: str = "data/demos"  # cache of the scripted-expert demos (.npz)
    n_demos: int = 2  # PAPER: 2 expert demos per task
    log_every: int = 1000  # environment steps between TensorBoard logs
    # Algorithm (PAPER Table 13 / TemporalOT's DrQ-v2)
    batch_size: int = 512
    buffer_size: int = 150_000  # transitions (agent steps)
    nstep: int = 3
    gamma: float = 0.9  # TemporalOT's discount (DrQ-v2's default is 0.99)
    tau: float = 0.005  # Polyak rate of the target critic
    lr: float = 1e-4  # Adam, actor, critic and encoder
    feature_dim: int = 50
    hidden_dim: int = 1024
    std_start: float = 0.4  # exploration std, linear in agent steps ...
    std_end: float = 0.0
    std_steps: int = 500_000  # ... over this many agent steps
    # PAPER/TemporalOT: std of the sampled actions in both updates (critic target, actor loss)
    update_std: float = 0.1
    std_clip: float = 0.3  # clip of that noise
    random_steps: int = 2000  # agent steps of uniform random actions
    update_after: int = 6000  # agent steps before the first update
    update_every: int = 2  # agent steps per update


class UsageError(Exception):
    """A bad flag or a missing file: printed without a traceback by the command line."""


def resolve(args: Args) -> Args:
    """Check every flag; map the paper's -v2 task names to MetaWorld 3's -v3 ones (said once)."""
    task = args.task
    if task.endswith("-v2") and f"{task[:-3]}-v3" in TASKS:
        print(f"drqv2.py: {task} is MetaWorld 3's {task[:-3]}-v3 (the v2 names are gone)")
        task = f"{task[:-3]}-v3"
    if task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    at_least_1 = "steps eval_every eval_episodes threads n_demos log_every batch_size buffer_size"
    for name in (at_least_1 + " nstep feature_dim hidden_dim update_every").split():
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not (0 <= args.gamma < 1 and 0 < args.tau <= 1 and 0 < args.lr < math.inf):
        raise UsageError(
            f"need 0 <= gamma < 1, 0 < tau <= 1, lr > 0 (got {args.gamma}, {args.tau}, {args.lr})"
        )
    if args.reward == "oracle" and args.cost_features != "state":
        raise UsageError("--cost-features only matters for the labelers, not --reward oracle")
    return dataclasses.replace(args, task=task)


# ===== Environment =====
class MetaWorld:
    """One MetaWorld v3 task as TemporalOT set it up: goal observable, object and goal randomised
    per reset, `horizon` raw steps, action repeat 2; pixels: 84x84 frames, stack of 3."""

    def __init__(self, task: str, pixels: bool, large_frames: bool = False, video: bool = False):
        import metaworld  # noqa: F401  (registers the envs)
        from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as GOAL_OBSERVABLE

        self.task, self.pixels, self.large_frames = task, pixels, large_frames
        self.horizon, camera = TASKS[task]
        render = "rgb_array" if pixels or large_frames or video else None
        self.env = GOAL_OBSERVABLE[f"{task}-goal-observable"](render_mode=render)
        self.env._freeze_rand_vec = False  # PAPER/TemporalOT: new object and goal every reset
        self.env.seeded_rand_vec = True  # drawn from the env's own RNG (seed()), not np.random
        self.env.max_path_length = max(self.env.max_path_length, self.horizon)
        if task == "basketball-v3":  # the reset vector's basket x, and the goal space's x
            reset, goal = self.env._random_reset_space, self.env.goal_space
            reset.low[3], reset.high[3] = -BASKETBALL_GOAL_X, BASKETBALL_GOAL_X
            goal.low[0], goal.high[0] = -BASKETBALL_GOAL_X, BASKETBALL_GOAL_X
        self.flip = camera.startswith("corner")  # MetaWorld's corner cameras render upside down
        if render:
            model = self.env.model  # fast software rendering (MACHINE_FEASIBILITY §4)
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
            model.mat_reflectance[:] = 0
            self.renderers = {
                size: MujocoRenderer(
                    model, self.env.data, width=size, height=size, camera_name=camera
                )
                for size in ((IMAGE,) if pixels or video else ()) + ((224,) if large_frames else ())
            }
        self.frames: list[np.ndarray] = []
        self.t = 0

    def frame(self, size: int = IMAGE) -> np.ndarray:
        """The current camera image, channels first (3, size, size) uint8, upright."""
        img = self.renderers[size].render("rgb_array")
        img = img[::-1] if self.flip else img
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def observation(self, state: np.ndarray) -> np.ndarray:
        return np.concatenate(self.frames) if self.pixels else state.astype(np.float32)

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(policy observation, state) of a new episode."""
        self.env.seed(seed)  # MetaWorld ignores reset(seed=...); seed() drives its object draws
        state, _ = self.env.reset()
        self.t = 0
        if self.pixels:
            self.frames = [self.frame()] * FRAME_STACK
        return self.observation(state), state

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool, bool]:
        """One agent step (ACTION_REPEAT raw steps, fewer at the horizon): observation, state,
        success flag after the step (the sparse oracle reward), done, success at the final step."""
        for _ in range(ACTION_REPEAT):
            state, _, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
            self.t += 1
            if self.t == self.horizon:
                break
        if self.pixels:
            self.frames = self.frames[1:] + [self.frame()]
        success, done = float(info["success"]), self.t >= self.horizon
        return self.observation(state), state, success, done, bool(done and success)

    def close(self) -> None:
        for renderer in getattr(self, "renderers", {}).values():
            renderer.close()
        self.env.close()


def agent_horizon(task: str) -> int:
    """Agent steps per episode: ceil(raw horizon / 2) (TemporalOT's env_horizon)."""
    return math.ceil(TASKS[task][0] / ACTION_REPEAT)


# ===== Expert demos =====
def scripted_policy(task: str):
    import metaworld.policies as policies

    name = "Sawyer" + "".join(w.capitalize() for w in task[:-3].split("-")) + "V3Policy"
    return getattr(policies, name)()


def collect_demo(env: MetaWorld, seed: int) -> dict | None:
    """One scripted-expert episode of `horizon` raw steps, kept only if successful at the final
    step (PAPER/TemporalOT). Every other state (and frame) before each action, from the reset
    one: ceil(horizon / 2) of them, matching action repeat 2."""
    policy = scripted_policy(env.task)
    env.env.seed(seed)
    state, _ = env.env.reset()
    states, actions, frames = [], [], []
    for _ in range(env.horizon):
        action = np.clip(policy.get_action(state), -1.0, 1.0)
        states.append(state)
        actions.append(action)
        if env.large_frames or env.pixels:
            frames.append(env.frame(224 if env.large_frames else IMAGE))
        state, _, _, _, info = env.env.step(action)
    if not info["success"]:
        return None
    demo = {"states": np.array(states[::2], np.float32), "actions": np.array(actions, np.float32)}
    return demo | ({"frames": np.array(frames[::2])} if frames else {})


def load_demos(args: Args) -> list[dict]:
    """The task's n_demos demos: from the .npz cache, or collected with --demo-seed and cached.
    The training --seed plays no part: every seed of a task learns from the same demos."""
    from importlib.metadata import version

    kind = "frames" if args.cost_features == "resnet" else "states"
    path = Path(args.demo_dir) / f"{args.task}__seed{args.demo_seed}__{args.n_demos}__{kind}.npz"
    if path.exists():
        with np.load(path) as z:  # data, never code: no pickle
            return [
                {k[len(f"{i}_") :]: z[k] for k in z.files if k.startswith(f"{i}_")}
                for i in range(args.n_demos)
            ]
    env = MetaWorld(args.task, pixels=False, large_frames=args.cost_features == "resnet")
    demos, attempt = [], 0
    while len(demos) < args.n_demos:
        if attempt >= 50 * args.n_demos:
            raise UsageError(
                f"the scripted {args.task} policy succeeded {len(demos)} of {attempt} times"
            )
        demo = collect_demo(
            env, seed=int(np.random.SeedSequence([args.demo_seed, 7, attempt]).generate_state(1)[0])
        )
        demos += [demo] if demo is not None else []
        attempt += 1
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{i}_{k}": v for i, d in enumerate(demos) for k, v in d.items()}
    versions = {p: version(p) for p in ("metaworld", "mujoco", "gymnasium")}
    versions |= {"seed": args.demo_seed, "attempts": attempt}
    arrays["meta"] = np.array(json.dumps(versions))
    atomic_write(path, lambda tmp: save_npz(tmp, arrays))
    print(f"drqv2.py: {len(demos)} demos of {args.task} ({attempt} attempts) cached in {path}")
    return demos


# ===== Cost features =====
def state_features(states: np.ndarray) -> np.ndarray:
    """The 39-dim states with the goal zeroed (TemporalOT recorded demo states so): the goal is
    random per reset and says nothing about how close the agent is to the expert."""
    x = np.array(states, dtype=np.float64)
    x[:, GOAL_DIMS] = 0.0
    return x


class ResNetFeatures:
    """PAPER/TemporalOT: frozen ImageNet ResNet-50 (conv1 .. layer4, eval mode) on 224x224 frames,
    ImageNet-normalised, flattened to 2048 x 7 x 7 = 100352 dims. Only when torchvision and the
    IMAGENET1K_V1 weights are already on disk: nothing is downloaded."""

    def __init__(self):
        try:
            import torchvision
            from torchvision.models import ResNet50_Weights
        except Exception as e:  # noqa: BLE001  (ImportError, or torchvision built for another torch)
            raise UsageError(f"--cost-features resnet needs a working torchvision ({e})") from e
        weights = ResNet50_Weights.IMAGENET1K_V1
        file = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
        if not file.exists():
            raise UsageError(f"--cost-features resnet needs the ResNet-50 weights at {file}")
        net = torchvision.models.resnet50()
        net.load_state_dict(torch.load(file, weights_only=True))
        self.trunk = nn.Sequential(*list(net.children())[:-2]).eval()
        self.mean = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
        self.std = torch.tensor([0.229, 0.224, 0.225])[:, None, None]

    @torch.no_grad()
    def __call__(self, frames: np.ndarray) -> np.ndarray:
        x = (torch.as_tensor(frames, dtype=torch.float32) / 255.0 - self.mean) / self.std
        return self.trunk(x).flatten(1).double().numpy()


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

    def load(self, z) -> None:
        n = int(z["n"])
        self.obs[:n], self.act[:n], self.rew[:n] = z["obs"], z["act"], z["rew"]
        self.n, self.next = n, int(z["next"])


# ===== Networks (DrQ-v2) =====
def weight_init(m: nn.Module) -> None:
    """DrQ-v2: orthogonal weights (gain sqrt 2 for convolutions), zero biases."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight, nn.init.calculate_gain("relu"))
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
    """ReLUs in place (Linear's backward needs only its input): one 2 MB pass fewer per layer."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out_dim),
    )


class Actor(nn.Module):
    def __init__(self, repr_dim: int, act_dim: int, feature_dim: int, hidden: int):
        super().__init__()
        self.trunk, self.policy = trunk(repr_dim, feature_dim), mlp(feature_dim, hidden, act_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """The mean action tanh(policy(trunk(h)))."""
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

    STATE = ("encoder", "actor", "critic", "critic_target", "actor_opt", "critic_opt")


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
    """PAPER/TemporalOT: linear from std_start to std_end over std_steps agent steps."""
    frac = min(agent_step / args.std_steps, 1.0)
    return args.std_start + frac * (args.std_end - args.std_start)


@torch.no_grad()
def act(agent: Agent, obs: np.ndarray, args: Args, agent_step: int, explore: bool) -> np.ndarray:
    x = torch.as_tensor(obs, device=args.device)[None].float()
    mean = agent.actor(agent.encoder(x))
    if not explore:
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

    PAPER/TemporalOT: a fixed std 0.1 here (its actor update); DrQ-v2 samples this action with its
    exploration schedule instead (std 1.0 -> 0.1 there)."""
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
    a_loss.backward(inputs=list(agent.actor.parameters()))
    agent.actor_opt.step()
    with torch.no_grad():
        for t, p in zip(agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
            t.lerp_(p, args.tau)
    return {"critic_loss": c_loss.detach(), "actor_loss": a_loss.detach()}


# ===== Episodes and their rewards =====
class Labeler:
    """Rewards of a finished episode: the oracle's success flags, or the labeled rewards against
    the best-matching demo, scaled by the first episode's 10 / sum|r| (kept in the checkpoint)."""

    def __init__(self, args: Args, demos: list[dict], scale: float | None = None):
        self.reward, self.scale = args.reward, scale
        self.features = ResNetFeatures() if args.cost_features == "resnet" else state_features
        key = "frames" if args.cost_features == "resnet" else "states"
        self.demos = [self.features(d[key]) for d in demos] if args.reward != "oracle" else []

    def __call__(self, next_states: np.ndarray, successes: np.ndarray) -> np.ndarray:
        """next_states (T, ...): the state (or 224 frame) after each step; reward t is labeled
        from state t + 1, TemporalOT's convention."""
        if self.reward == "oracle":
            return successes.astype(np.float32)
        raw = otirl_min.online_episode_rewards(self.features(next_states), self.demos, self.reward)
        if self.scale is None:
            self.scale = otirl_min.first_episode_scale(raw)  # PAPER App. B.1: fixed from now on
        return (self.scale * raw).astype(np.float32)


def run_episode(env: MetaWorld, agent: Agent, args: Args, seed: int, agent_step: int,
                explore: bool, video: list | None = None) -> dict:  # fmt: skip
    """One episode; returns observations (T + 1), actions, next states, success flags."""
    obs, state = env.reset(seed)
    record = {"obs": [env.frames[-1] if env.pixels else obs], "act": [], "next": [], "succ": []}
    done, final_success = False, False
    while not done:
        action = act(agent, obs, args, agent_step, explore)
        obs, state, success, done, final_success = env.step(action)
        record["obs"].append(env.frames[-1] if env.pixels else obs)
        record["act"].append(action)
        record["next"].append(env.frame(224) if env.large_frames else state)
        record["succ"].append(success)
        agent_step += explore
        if video is not None:
            video.append(env.frame().transpose(1, 2, 0))
    return {k: np.array(v) for k, v in record.items()} | {"success": final_success}


def evaluate(agent: Agent, env: MetaWorld, args: Args, step: int, video: list | None) -> dict:
    """PAPER: deterministic actions, success = the success flag at the final step, per episode."""
    results = []
    for ep in range(args.eval_episodes):
        seed = int(np.random.SeedSequence([args.seed, step, ep, 1]).generate_state(1)[0])
        episode = run_episode(env, agent, args, seed, 0, False, video if ep == 0 else None)
        results.append((episode["success"], float(episode["succ"].sum())))
    return {
        "step": step,
        "success_rate": float(np.mean([s for s, _ in results])),
        "mean_return": float(np.mean([r for _, r in results])),
    }


# ===== Checkpoints and summary =====
def atomic_write(path: Path, write) -> None:
    """write(tmp), then rename onto path; tmp is per process (runs may cache the same demos)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(run: Run) -> None:
    state = {name: getattr(run.agent, name).state_dict() for name in Agent.STATE}
    rng = {
        "torch": torch.get_rng_state(),
        "numpy_global": _np_global(),
        "python": random.getstate(),
    }
    state["rng"] = rng | {"sampler": json.dumps(run.rng.bit_generator.state)}
    state |= {"progress": run.progress, "scale": run.labeler.scale}
    state["config"] = dataclasses.asdict(run.args)
    atomic_write(run.dir / "replay.npz", lambda tmp: save_npz(tmp, run.replay.state_dict()))
    atomic_write(run.dir / "checkpoint.pt", lambda tmp: torch.save(state, tmp))


def save_npz(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:  # a file object: savez would append ".npz" to the .tmp name
        np.savez_compressed(f, **arrays)


def _np_global():
    name, keys, *rest = np.random.get_state()  # noqa: NPY002
    return (name, torch.as_tensor(keys.astype(np.int64)), *rest)


def load_checkpoint(run_dir: Path, args: Args) -> tuple[dict, dict]:
    try:
        ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True, map_location=args.device)
        replay = dict(np.load(run_dir / "replay.npz"))
    except Exception as e:  # noqa: BLE001  (truncated, missing, not ours: all "unreadable")
        raise UsageError(
            f"{run_dir} has no readable checkpoint.pt + replay.npz ({e}); start afresh"
        ) from e
    free = {"out", "resume", "threads", "device", "capture_video", "log_every", "demo_dir"}
    now = dataclasses.asdict(args)
    diff = {k: (v, now[k]) for k, v in ckpt["config"].items() if k not in free and now.get(k) != v}
    if diff:
        raise UsageError(f"--resume with settings that differ from the checkpoint's: {diff}")
    return ckpt, replay


def summary(run: Run) -> dict:
    p, hist = run.progress, run.progress["history"]
    last4 = [100.0 * h["success_rate"] for h in hist[-4:]]
    avg4 = float(np.mean(last4)) if last4 else None
    return {
        "algo": algo_name(run.args),
        "env": run.args.task,
        "task": run.args.task,
        "reward": run.args.reward,
        "seed": run.args.seed,
        "obs": run.args.obs,
        "cost_features": run.args.cost_features,
        "steps": p["env_steps"],
        "total_steps": run.args.steps,
        "evaluations": hist,
        "success_rate_avg4": avg4,  # PAPER: x100, mean of the last four
        "normalized_scores": [
            {"step": h["step"], "normalized_score": 100.0 * h["success_rate"]} for h in hist
        ],
        "normalized_score_avg4": avg4,
        "env_steps_per_second": p["env_steps"] / p["wall_train"] if p["wall_train"] else None,
        "updates_per_second": p["updates"] / p["update_seconds"] if p["update_seconds"] else None,
        "seconds": {
            k: p[k] for k in ("wall_train", "update_seconds", "label_seconds", "eval_seconds")
        },
        "reward_scale": run.labeler.scale,
        "replay_mb": p.get("replay_mb"),
        "config": dataclasses.asdict(run.args),
        "torch": torch.__version__,
    }


# ===== Training =====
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
    progress: dict
    dir: Path


def start_run(args: Args) -> Run:
    args = resolve(args)
    torch.set_num_threads(args.threads)
    run_dir = Path(args.out) / f"{args.task}__{algo_name(args)}__{args.reward}__{args.seed}"
    resume = args.resume and (run_dir / "checkpoint.pt").exists()
    ckpt, replay_state = load_checkpoint(run_dir, args) if resume else (None, None)
    demos = load_demos(args) if args.reward != "oracle" else []
    resnet = args.cost_features == "resnet"
    pixels = args.obs == "pixels"
    env = MetaWorld(args.task, pixels, resnet)
    eval_env = MetaWorld(args.task, pixels, resnet, video=args.capture_video)
    obs, _ = env.reset(0)
    T, act_dim = agent_horizon(args.task), env.env.action_space.shape[0]
    # Seeded here, after the demos (cached or collected) and the envs (whose construction draws
    # from np.random), so that the same seed gives the same run either way.
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002
    torch.manual_seed(args.seed)
    agent = make_agent(obs.shape, act_dim, args)
    replay = Replay(args.buffer_size, T, obs.shape, act_dim, args.obs == "pixels")
    labeler = Labeler(args, demos)
    rng = np.random.default_rng(args.seed)
    progress = dict.fromkeys(("agent_steps", "env_steps", "episodes", "updates"), 0)
    progress |= dict.fromkeys(
        ("wall_train", "update_seconds", "label_seconds", "eval_seconds"), 0.0
    )
    progress |= {"history": [], "next_eval": args.eval_every}
    if ckpt is not None:
        for name in Agent.STATE:
            getattr(agent, name).load_state_dict(ckpt[name])
        replay.load(replay_state)
        labeler.scale, progress = ckpt["scale"], ckpt["progress"]
        rng.bit_generator.state = json.loads(ckpt["rng"]["sampler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        name, keys, *rest = ckpt["rng"]["numpy_global"]
        np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))  # noqa: NPY002
        random.setstate(ckpt["rng"]["python"])
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(run_dir), purge_step=progress["env_steps"])
    return Run(args, env, eval_env, agent, replay, labeler, rng, writer, progress, run_dir)


def train_episode(run: Run) -> None:
    """Collect one episode, label it, store it, and take this episode's updates."""
    args, p = run.args, run.progress
    agent_step = p["agent_steps"]
    seed = int(np.random.SeedSequence([args.seed, p["episodes"]]).generate_state(1)[0])
    episode = run_episode(run.env, run.agent, args, seed, agent_step, explore=True)
    t0 = time.perf_counter()
    rewards = run.labeler(episode["next"], episode["succ"])
    p["label_seconds"] += time.perf_counter() - t0
    run.replay.add(episode["obs"], episode["act"], rewards)
    T = len(episode["act"])
    t0 = time.perf_counter()
    # DEVIATION: the updates due during an episode run when it ends (its rewards exist only then);
    # TemporalOT interleaves them with the episode's steps, on the same earlier data.
    losses = None
    for k in range(T):  # one update per update_every agent steps
        step = agent_step + k + 1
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
    run.writer.add_scalar("charts/episode_return", float(rewards.sum()), p["env_steps"])
    run.writer.add_scalar("charts/episode_success", float(episode["success"]), p["env_steps"])


def log_scalars(run: Run) -> None:
    """Every --log-every env steps: the last update's losses, env steps/s, exploration std."""
    p, step = run.progress, run.progress["env_steps"]
    for name, value in p.get("last_losses", {}).items():
        run.writer.add_scalar(f"losses/{name}", value, step)
    run.writer.add_scalar("charts/SPS", step / p["wall_train"], step)  # env steps/s
    run.writer.add_scalar(
        "charts/exploration_std", exploration_std(run.args, p["agent_steps"]), step
    )


def evaluate_and_save(run: Run) -> float:
    args, p = run.args, run.progress
    video = [] if args.capture_video and p["env_steps"] >= args.steps else None
    t0 = time.perf_counter()
    result = evaluate(run.agent, run.eval_env, args, p["env_steps"], video)
    p["eval_seconds"] += time.perf_counter() - t0
    p["history"].append(result)
    p["next_eval"] += args.eval_every
    run.writer.add_scalar("eval/success_rate", result["success_rate"], p["env_steps"])
    run.writer.add_scalar("eval/mean_return", result["mean_return"], p["env_steps"])
    if video:
        import imageio  # comes with metaworld

        imageio.mimsave(run.dir / f"eval_{p['env_steps']}.gif", video, duration=0.1)
    save_checkpoint(run)
    p["replay_mb"] = round((run.dir / "replay.npz").stat().st_size / 2**20, 2)
    atomic_write(
        run.dir / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary(run), indent=2))
    )
    return result["success_rate"]


def train(run: Run) -> dict:
    args, p = run.args, run.progress
    every = 1 if sys.stderr.isatty() else 60
    desc, unit = f"{args.task} {args.reward}", "env-step"
    bar = tqdm(total=args.steps, initial=p["env_steps"], desc=desc, mininterval=every, unit=unit)
    while p["env_steps"] < args.steps:
        t0, before = time.perf_counter(), p["env_steps"]
        train_episode(run)
        p["wall_train"] += time.perf_counter() - t0
        if p["env_steps"] // args.log_every > before // args.log_every:
            log_scalars(run)
        bar.update(p["env_steps"] - bar.n)
        if p["env_steps"] >= p["next_eval"] or p["env_steps"] >= args.steps:
            success = evaluate_and_save(run)
            bar.set_postfix(success=f"{success:.2f}")
    bar.close()
    return summary(run)


def main(args: Args) -> dict:
    run = start_run(args)
    try:
        return train(run)
    finally:
        run.writer.close()
        run.env.close()
        run.eval_env.close()


def cli() -> None:
    try:
        result = main(tyro.cli(Args))
    except UsageError as e:
        print(f"drqv2.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    keys = ("algo", "task", "reward", "seed", "steps", "success_rate_avg4")
    print(json.dumps({k: result[k] for k in keys}))


if __name__ == "__main__":
    cli()
