"""D4RL-style MuJoCo datasets made locally: train a SAC behaviour policy, then roll it out.

    python make_dataset.py train --env Hopper-v5 --time-budget-min 55   # SAC behaviour policy
    python make_dataset.py export --run-dir data/behaviour/hopper       # medium/expert -> policies/
    python make_dataset.py --env hopper-medium-replay-local [--size N] [--seed S]   # one dataset

Files go to offline_data.dataset_dir() ($D4RL_DATASET_DIR or ~/.d4rl/datasets) as "<id>.hdf5".
PAPER: SAC v2 (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications"); recipes from
D4RL (Fu et al. 2020, Sec. 5 and scripts/generation/mujoco).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import re
import sys
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import bookkeeping as bk
from offline_data import LOCAL_IDS, dataset_dir

ENVS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
RECIPES = ("random", "medium", "medium-replay", "expert", "medium-expert")
POLICY_DIR = Path(__file__).resolve().parent / "policies"
BUFFER_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
BUFFER_KEYS += ("qpos", "qvel")
SAMPLE_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # PAPER: SAC reference implementation's clamp


@dataclasses.dataclass
class TrainArgs:
    """Train a SAC behaviour policy; checkpoints + eval returns + replay buffer go to --out-dir."""

    env: str = "Hopper-v5"  # gymnasium id
    total_steps: int = 1_000_000  # environment steps (buffer capacity)
    time_budget_min: float = 0.0  # stop (with a final checkpoint) after this many minutes; 0 = none
    learning_starts: int = 10_000  # PAPER: uniform-random warm-up steps before any update
    batch_size: int = 256  # PAPER: SAC v2 Table 1
    lr: float = 3e-4  # PAPER: SAC v2 Table 1 (all networks and alpha)
    gamma: float = 0.99
    tau: float = 5e-3  # PAPER: target smoothing coefficient
    hidden: int = 256  # PAPER: 2 hidden layers of 256
    eval_every: int = 10_000  # env steps between checkpoints
    eval_episodes: int = 10  # deterministic (mean-action) evaluation episodes
    seed: int = 0
    out_dir: str | None = None  # default data/behaviour/<env short name>
    resume: bool = True  # continue from <out-dir>/train_state.pt if it exists


@dataclasses.dataclass
class ExportArgs:
    """Copy the medium (eval return nearest 1/3 of the final one) and expert (final) actors to
    policies/, with a manifest and the replay-buffer prefix for medium-replay."""

    run_dir: str  # a `train` output folder
    policy_dir: str = str(POLICY_DIR)
    expert_step: int | None = None  # checkpoint step to use as expert; default: the final one


@dataclasses.dataclass
class BuildArgs:
    """Build one "<hopper|halfcheetah|walker2d>-<recipe>-local" dataset in D4RL's HDF5 layout.
    Other commands: `make_dataset.py train --help`, `make_dataset.py export --help`."""

    env: str  # e.g. hopper-medium-replay-local
    size: int | None = None  # transitions (per part of medium-expert); default 1M / whole buffer
    seed: int = 0
    num_envs: int = 10  # rollouts batched over a gymnasium vector env
    policy_dir: str = str(POLICY_DIR)
    out: str | None = None  # output file; default <dataset_dir>/<env>.hdf5
    overwrite: bool = False  # replace an existing output file (default: refuse)


# ----------------------------------------------------------------------------- networks
def mlp(d_in: int, d_out: int, hidden: int) -> nn.Sequential:
    """PAPER: SAC v2 Table 1, two hidden layers of 256 ReLU units."""
    layers = [nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(hidden, d_out))


class Actor(nn.Module):
    """PAPER: tanh-squashed diagonal Gaussian policy, 2x256 ReLU MLP."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, hidden)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None):
        """Reparameterised a = tanh(mu + sigma*eps) and its log-probability (SAC v2 App. C)."""
        mean, log_std = self(obs)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        u = mean + log_std.exp() * eps
        # log N(u) - sum log(1 - tanh(u)^2), the latter as 2(log2 - u - softplus(-2u)) (stable)
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), logp

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class EnsembleCritic(nn.Module):
    """PAPER: twin soft Q-functions (clipped double Q), 2x256 ReLU MLPs on [s, a]; output (E, B)."""

    def __init__(self, in_dim: int, hidden: int = 256, n: int = 2):
        super().__init__()
        # Separate Linear stacks: on 1 CPU thread they take the same time as iql.py's batched bmm
        # ensemble (2.16-2.18 vs 2.01-2.20 ms fwd+bwd, twin 2x256 critics, batch 256, measured
        # twice, alternating), so the plainer form is kept here.
        self.qs = nn.ModuleList(mlp(in_dim, 1, hidden) for _ in range(n))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1)
        return torch.stack([q(x).squeeze(-1) for q in self.qs])


# ----------------------------------------------------------------------------- losses (pure)
def critic_loss(critic, critic_target, actor, alpha, batch, gamma: float) -> torch.Tensor:
    obs, act, rew, next_obs, term = batch
    with torch.no_grad():
        next_act, next_logp = actor.sample(next_obs)
        q_next = critic_target(next_obs, next_act).min(0).values - alpha * next_logp
        target = rew + gamma * (1.0 - term) * q_next  # PAPER: soft Bellman backup, eq. (3)
    return F.mse_loss(critic(obs, act), target.expand(2, -1), reduction="none").mean(1).sum()


def actor_loss(critic, actor, alpha, obs) -> tuple[torch.Tensor, torch.Tensor]:
    act, logp = actor.sample(obs)
    return (alpha * logp - critic(obs, act).min(0).values).mean(), logp.detach()  # PAPER: eq. (7)


def alpha_loss(log_alpha, logp, target_entropy: float) -> torch.Tensor:
    return -(log_alpha * (logp + target_entropy)).mean()  # PAPER: eq. (18), softlearning form


# ----------------------------------------------------------------------------- training
class SAC:
    def __init__(self, obs_dim: int, act_dim: int, args: TrainArgs):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, args.hidden)
        self.critic = EnsembleCritic(obs_dim + act_dim, args.hidden)
        self.critic_target = EnsembleCritic(obs_dim + act_dim, args.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.target_entropy = -float(act_dim)  # PAPER: target entropy -|A|
        params = {"actor": self.actor.parameters(), "critic": self.critic.parameters()}
        params["alpha"] = [self.log_alpha]
        self.opts = {k: torch.optim.Adam(p, lr=args.lr, fused=True) for k, p in params.items()}

    def state_dict(self) -> dict:
        sd = {k: getattr(self, k).state_dict() for k in ("actor", "critic", "critic_target")}
        sd |= {f"opt_{k}": o.state_dict() for k, o in self.opts.items()}
        return sd | {"log_alpha": self.log_alpha.data}

    def load_state_dict(self, sd: dict) -> None:
        for k in ("actor", "critic", "critic_target"):
            getattr(self, k).load_state_dict(sd[k])
        self.log_alpha.data.copy_(sd["log_alpha"])
        for k, o in self.opts.items():
            o.load_state_dict(sd[f"opt_{k}"])

    def update(self, batch) -> torch.Tensor:
        """One SAC v2 step: critics, actor, temperature, Polyak target; no host synchronisation."""
        alpha = self.log_alpha.detach().exp()
        q_loss = critic_loss(
            self.critic, self.critic_target, self.actor, alpha, batch, self.args.gamma
        )
        self._step("critic", q_loss)
        self.critic.requires_grad_(False)
        pi_loss, logp = actor_loss(self.critic, self.actor, alpha, batch[0])
        self._step("actor", pi_loss)
        self.critic.requires_grad_(True)
        self._step("alpha", alpha_loss(self.log_alpha, logp, self.target_entropy))
        tgt, src = list(self.critic_target.parameters()), list(self.critic.parameters())
        torch._foreach_lerp_(tgt, src, self.args.tau)  # PAPER: Polyak averaging with tau
        return torch.stack([q_loss.detach(), pi_loss.detach(), alpha])

    def _step(self, name: str, loss: torch.Tensor) -> None:
        self.opts[name].zero_grad(set_to_none=True)
        loss.backward()
        self.opts[name].step()


def evaluate(
    actor: Actor, env_name: str, episodes: int, seed: int, stochastic: bool = False
) -> np.ndarray:
    """Returns of `episodes` episodes run in lockstep: mean actions, or (stochastic) actions
    sampled as the datasets' rollouts sample them, from a generator seeded with `seed`."""
    envs = [gym.make(env_name) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    returns, alive = np.zeros(episodes), np.ones(episodes, bool)
    gen = torch.Generator().manual_seed(seed)
    while alive.any():
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            act = (actor.sample(x, gen)[0] if stochastic else actor.act(x)).numpy()
        for i in np.flatnonzero(alive):
            obs[i], r, term, trunc, _ = envs[i].step(act[i])
            returns[i] += r
            alive[i] = not (term or trunc)
    return returns


def open_buffer(out_dir: Path, env: gym.Env, n: int, mode: str) -> dict[str, np.ndarray]:
    """The full replay buffer as float32 .npy memmaps (kept for medium-replay, reused on resume)."""
    d_obs, d_act = env.observation_space.shape[0], env.action_space.shape[0]
    dims = [d_obs, d_act, None, None, None, d_obs, env.unwrapped.model.nq, env.unwrapped.model.nv]
    return {
        k: np.lib.format.open_memmap(
            out_dir / f"buffer_{k}.npy", mode, np.float32, (n,) if d is None else (n, d)
        )
        for k, d in zip(BUFFER_KEYS, dims, strict=True)
    }


def write_json(path: Path, obj) -> None:
    bk.atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=1)))


TRAIN_CHECKS = {  # bk.check_flags: refused in one line before any work (exit code 2 from cli)
    **dict.fromkeys(
        ["total_steps", "batch_size", "hidden", "eval_every", "eval_episodes"], bk.AT_LEAST_1
    ),
    "learning_starts": bk.NON_NEGATIVE,
    "seed": bk.SEED,
    "lr": bk.POSITIVE,
    "gamma": ("in [0, 1]", lambda v: 0 <= v <= 1),
    "tau": ("in (0, 1]", lambda v: 0 < v <= 1),
    "time_budget_min": (">= 0 (0 = no budget)", lambda v: 0 <= v < math.inf),
}
BUILD_CHECKS = {
    "size": (">= 1 transitions", lambda v: v >= 1),  # None (the default, 1M) is not checked
    "seed": bk.SEED,
    "num_envs": (">= 1 sub-envs", lambda v: v >= 1),
}


def train(args: TrainArgs) -> None:
    bk.check_flags(args, TRAIN_CHECKS)
    if args.out_dir is not None and Path(args.out_dir).is_file():
        raise ValueError(f"--out-dir {args.out_dir} is a file; give a folder")
    bk.check_mujoco_gl()
    try:  # an unknown env is one line, before any folder is made
        env = gym.make(args.env)
    except gym.error.Error as e:
        raise ValueError(f"--env {args.env}: {str(e).strip().splitlines()[0]}") from e
    torch.set_num_threads(1)
    out_dir = Path(args.out_dir or f"data/behaviour/{args.env.split('-')[0].lower()}")
    out_dir.mkdir(parents=True, exist_ok=True)
    if not (np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)):
        raise ValueError(f"{args.env}: actions must lie in [-1, 1]")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    data = env.unwrapped.data  # MuJoCo state: infos/qpos, infos/qvel
    torch.manual_seed(args.seed)  # before the networks are initialised
    sac = SAC(obs_dim, act_dim, args)
    state_path = out_dir / "train_state.pt"
    resume = args.resume and state_path.exists()
    buf = open_buffer(out_dir, env, args.total_steps, "r+" if resume else "w+")
    if len(buf["rewards"]) != args.total_steps:
        raise ValueError(
            f"{out_dir} holds a buffer of {len(buf['rewards'])} steps; resume with "
            f"--total-steps {len(buf['rewards'])} or use a new --out-dir"
        )
    if resume:
        state = torch.load(state_path, weights_only=True)
        sac.load_state_dict(state["sac"])
        torch.set_rng_state(state["rng"])
        step, episode = int(state["step"]), int(state["episode"])
        log = json.loads((out_dir / "log.json").read_text())
        # log.json is written before train_state.pt: rows past the state are from a killed save
        log["checkpoints"] = [c for c in log["checkpoints"] if c["step"] <= step]
        print(f"resumed at step {step}")
        log.setdefault("resumed", []).append({"step": step, "args": bk.config_of(args)})
        # DEVIATION: a resumed run starts a fresh episode (the simulator state is not saved), so
        # the interrupted one ends here, as a timeout (else the loader would merge the two).
        close_interrupted_episode(buf, step)
    else:
        step, episode = 0, 0
        log = {"env": args.env, "args": bk.config_of(args), "checkpoints": []}
    tensors = {k: torch.from_numpy(v) for k, v in buf.items()}  # shares memory with the memmaps
    obs, _ = env.reset(seed=args.seed + episode)
    ep_ret, t0, metrics, step0, recent = 0.0, time.monotonic(), torch.zeros(3), step, [0.0]
    while step < args.total_steps:
        buf["observations"][step] = obs
        buf["qpos"][step], buf["qvel"][step] = data.qpos, data.qvel
        if step < args.learning_starts:
            act = (torch.rand(act_dim) * 2 - 1).numpy()  # PAPER: uniform warm-up
        else:
            with torch.no_grad():
                act = sac.actor.sample(torch.as_tensor(obs, dtype=torch.float32))[0].numpy()
        next_obs, rew, term, trunc, _ = env.step(act)
        ep_ret += rew
        buf["actions"][step], buf["rewards"][step] = act, rew
        buf["next_observations"][step] = next_obs
        buf["terminals"][step], buf["timeouts"][step] = term, trunc and not term
        step += 1
        obs = next_obs
        if term or trunc:
            recent = (recent + [ep_ret])[-10:]
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            ep_ret = 0.0
        if step >= args.learning_starts:
            idx = torch.randint(0, step, (args.batch_size,))
            batch = [tensors[k][idx] for k in SAMPLE_KEYS]
            metrics = sac.update(batch)
        out_of_time = args.time_budget_min > 0 and time.monotonic() - t0 > 60 * args.time_budget_min
        if step % args.eval_every == 0 or step == args.total_steps or out_of_time:
            returns = evaluate(sac.actor, args.env, args.eval_episodes, seed=10_000)
            stats = dict(
                wall_s=round(time.monotonic() - t0, 1), train_return_last10=np.mean(recent)
            )
            save_checkpoint(out_dir, sac, buf, log, step, episode, returns, metrics, stats)
            sps = (step - step0) / (time.monotonic() - t0)
            print(
                f"step {step} return {returns.mean():.1f} +- {returns.std():.1f} {sps:.0f} sps",
                flush=True,
            )
            if out_of_time:
                break


def close_interrupted_episode(buf: dict, step: int) -> None:
    """Flag row step - 1 as a timeout unless the episode there already ended."""
    if step > 0 and not (buf["terminals"][step - 1] or buf["timeouts"][step - 1]):
        buf["timeouts"][step - 1] = 1.0


def save_checkpoint(out_dir, sac, buf, log, step, episode, returns, metrics, stats) -> None:
    """The actor (weights only) with its eval return in log.json, and the full training state."""
    ckpt = f"actor_{step:07d}.pt"
    bk.atomic_write(out_dir / ckpt, lambda tmp: torch.save(sac.actor.state_dict(), tmp))
    q_loss, pi_loss, alpha = metrics.tolist()
    row = dict(step=step, file=ckpt, return_mean=returns.mean(), return_std=returns.std())
    row |= dict(q_loss=q_loss, pi_loss=pi_loss, alpha=alpha, episode=episode) | stats
    log["checkpoints"].append(
        {k: v if isinstance(v, str | int) else float(v) for k, v in row.items()}
    )
    log["steps_done"] = step
    write_json(out_dir / "log.json", log)  # first: a kill before the state only repeats this save
    for v in buf.values():
        v.flush()
    state = {"sac": sac.state_dict(), "rng": torch.get_rng_state(), "step": step}
    state |= {"episode": episode}
    bk.atomic_write(out_dir / "train_state.pt", lambda tmp: torch.save(state, tmp))


# ----------------------------------------------------------------------------- export
def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def pick_medium(checkpoints: list[dict], expert_return: float) -> dict:
    """D4RL (Fu et al. 2020, Sec. 5): medium = the policy trained to ~1/3 of the expert's return.

    D4RL stopped a run once it reached that level, so only checkpoints from before the run first
    reaches 2/3 of the expert return qualify (a later dip of a near-expert policy is no medium
    policy, and its replay buffer would be mostly near-expert data); of those, the one nearest 1/3.
    """
    first_good = next(
        i for i, c in enumerate(checkpoints) if c["return_mean"] >= 2 * expert_return / 3
    )
    return min(
        checkpoints[: max(first_good, 1)], key=lambda c: abs(c["return_mean"] - expert_return / 3)
    )


def train_command(train_args: dict) -> str:
    """The `make_dataset.py train` command line that differs from the defaults in `train_args`."""
    defaults = dataclasses.asdict(TrainArgs())
    flags = [
        f"--{k.replace('_', '-')} {v}"
        for k, v in train_args.items()
        if k in defaults and (v != defaults[k] or k == "env") and k != "resume"
    ]
    return " ".join(["python make_dataset.py train", *flags])


def policy_returns(actor: Actor, env_name: str, episodes: int = 10) -> dict:
    """The manifest's returns over `episodes` episodes: mean actions (`deterministic_*`) and the
    sampled actions the datasets are rolled out with (`stochastic_*`)."""
    out = {}
    for mode in ("deterministic", "stochastic"):
        r = evaluate(actor, env_name, episodes, seed=20_000, stochastic=mode == "stochastic")
        out |= {f"{mode}_return_mean": float(r.mean()), f"{mode}_return_std": float(r.std())}
    return out


def export(args: ExportArgs) -> None:
    run, out = Path(args.run_dir), Path(args.policy_dir)
    log = json.loads((run / "log.json").read_text())
    short = next(k for k, v in ENVS.items() if v == log["env"])
    by_step = {c["step"]: c for c in log["checkpoints"]}
    if args.expert_step is not None and args.expert_step not in by_step:
        raise ValueError(f"--expert-step {args.expert_step}: no such checkpoint in {run}")
    # PAPER: D4RL expert = the fully trained policy (the final checkpoint unless --expert-step)
    expert = by_step[args.expert_step] if args.expert_step else log["checkpoints"][-1]
    earlier = [c for c in log["checkpoints"] if c["step"] <= expert["step"]]
    medium = pick_medium(earlier, expert["return_mean"])
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    entry = {"env": log["env"], "train_steps": log["steps_done"], "args": log["args"]}
    export_cmd = f"python make_dataset.py export --run-dir {run}"
    export_cmd += f" --expert-step {args.expert_step}" if args.expert_step else ""
    resumes = [train_command(r["args"]) for r in log.get("resumed", [])]
    entry["commands"] = [train_command(log["args"]), *resumes, export_cmd]
    for name, ckpt in (("medium", medium), ("expert", expert)):
        dst = out / f"{short}-{name}.pt"
        dst.write_bytes((run / ckpt["file"]).read_bytes())
        entry[name] = {"file": dst.name, "sha256": sha256(dst)} | {
            k: ckpt[k] for k in ("step", "return_mean", "return_std")
        }
        entry[name] |= policy_returns(load_actor(dst), log["env"])
    # PAPER: D4RL medium-replay = the replay buffer up to the point the medium policy was saved.
    n = medium["step"]
    buf = {k: np.load(run / f"buffer_{k}.npy", mmap_mode="r")[:n] for k in BUFFER_KEYS}
    dst = out / f"{short}-medium-replay-buffer.npz"
    np.savez_compressed(dst, **buf)
    entry["medium_replay_buffer"] = {"file": dst.name, "size": n, "sha256": sha256(dst)}
    entry["all_checkpoints"] = [
        {k: c[k] for k in ("step", "return_mean", "return_std")} for c in log["checkpoints"]
    ]
    manifest[short] = entry
    write_json(manifest_path, manifest)
    mb = dst.stat().st_size / 2**20
    print(
        f"{short}: medium step {medium['step']} ({medium['return_mean']:.0f}), expert step "
        f"{expert['step']} ({expert['return_mean']:.0f}), medium-replay buffer {mb:.1f} MB"
    )


# ----------------------------------------------------------------------------- datasets
def parse_id(env_id: str) -> tuple[str, str]:
    m = re.fullmatch(rf"({'|'.join(ENVS)})-({'|'.join(RECIPES)})-local", env_id)
    if m is None:
        raise ValueError(f"unknown local dataset id {env_id!r}; known ids: {', '.join(LOCAL_IDS)}")
    return m.group(1), m.group(2)


def load_manifest(policy_dir: Path, short: str) -> dict:
    path = Path(policy_dir) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: train and export a policy first "
            f"(python make_dataset.py train --env {ENVS[short]})"
        )
    manifest = json.loads(path.read_text())
    if short not in manifest:
        raise FileNotFoundError(
            f"no {short} policies in {path}; run `python make_dataset.py "
            f"train --env {ENVS[short]}` then export"
        )
    return manifest[short]


def load_actor(path: Path, expected_sha256: str | None = None) -> Actor:
    """Load an actor state_dict (weights only); clear errors for a missing or corrupt file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy checkpoint {path} not found")
    if expected_sha256 is not None and sha256(path) != expected_sha256:
        raise ValueError(f"policy checkpoint {path} is corrupt: sha256 differs from the manifest")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        (hidden, obs_dim), act_dim = sd["net.0.weight"].shape, sd["net.4.weight"].shape[0] // 2
        actor = Actor(obs_dim, act_dim, hidden)
        actor.load_state_dict(sd)
    except Exception as e:  # unpickling, missing keys, wrong shapes
        raise ValueError(
            f"policy checkpoint {path} is corrupt (not an actor state_dict): {e}"
        ) from e
    return actor


def rollout(env_name: str, actor: Actor | None, size: int, seed: int, num_envs: int) -> dict:
    """`size` transitions from `num_envs` sub-envs that each run ceil(size / num_envs) steps.

    actor=None: uniform random actions. Otherwise the stochastic policy is sampled, as D4RL did.
    D4RL: one env ran until the dataset was full and its last, partial episode was kept;
    here each sub-env's stream is such a run (its partial last episode kept and flagged as a
    timeout), and the streams are stored one after another, cut to `size`. Stopping on a step
    count, not on finished episodes, keeps long episodes as likely as short ones.
    """
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_name) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    gen = torch.Generator().manual_seed(seed)
    obs, _ = envs.reset(seed=seed)  # sub-env i gets seed + i, later resets use its own RNG
    steps = []
    for _ in range(math.ceil(size / num_envs)):
        sims = [e.unwrapped.data for e in envs.envs]
        qpos, qvel = np.stack([d.qpos for d in sims]), np.stack([d.qvel for d in sims])
        with torch.no_grad():
            if actor is None:  # DEVIATION: issue asks for uniform actions (D4RL: random-init SAC)
                act = torch.rand((num_envs, envs.single_action_space.shape[0]), generator=gen)
                act = act * 2 - 1
            else:
                act = actor.sample(torch.as_tensor(obs, dtype=torch.float32), generator=gen)[0]
        act = act.numpy()
        next_obs, rew, term, trunc, info = envs.step(act)
        final = next_obs.copy()
        for i in np.flatnonzero(term | trunc):  # SAME_STEP autoreset: next_obs is the reset obs
            final[i] = info["final_obs"][i]
        steps.append((obs, act, rew, term, trunc & ~term, final, qpos, qvel))
        obs = next_obs
    envs.close()
    # (T, num_envs, ...) -> sub-env streams one after another, cut to size
    data = {
        k: np.stack([s[j] for s in steps]).swapaxes(0, 1).reshape(-1, *steps[0][j].shape[1:])
        for j, k in enumerate(BUFFER_KEYS)
    }
    data = {k: v[:size].astype(np.float32) for k, v in data.items()}
    stream_end = np.zeros(len(steps) * num_envs, dtype=bool)
    stream_end[len(steps) - 1 :: len(steps)] = True
    stream_end[size - 1] = True  # where the last stream is cut
    data["timeouts"][stream_end[:size] & (data["terminals"] == 0)] = 1.0
    return data


def episode_returns(data: dict) -> np.ndarray:
    ends = np.flatnonzero((data["terminals"] > 0) | (data["timeouts"] > 0))
    return np.array([s.sum() for s in np.split(data["rewards"], ends + 1)[:-1]])


def write_hdf5(path: Path, data: dict, metadata: dict) -> None:
    """D4RL layout; no timestamps so that equal inputs give byte-identical files."""
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w", track_order=False) as f:
            for k in BUFFER_KEYS:
                name = f"infos/{k}" if k in ("qpos", "qvel") else k
                v = data[k].astype(bool) if k in ("terminals", "timeouts") else data[k]
                f.create_dataset(name, data=v, track_times=False)
            meta = f.create_group("metadata", track_order=False)
            for k, v in metadata.items():
                meta.attrs[k] = v

    try:
        bk.atomic_write(path, write)
    except (OSError, bk.UsageError) as e:
        # A file system made read-only since the start (remounted so after errors, say): h5py's
        # EROFS, which atomic_write names in one line; here with the flag that fixes it.
        if not read_only(e):
            raise
        raise ValueError(f"cannot write {path}: its file system is read-only; write to another "
                         "--out (nothing was written)") from e  # fmt: skip


def read_only(error: BaseException | None) -> bool:
    """Whether `error`, or one it was raised from or while handling, is EROFS."""
    while error is not None:
        if isinstance(error, OSError) and error.errno == errno.EROFS:
            return True
        error = error.__cause__ or error.__context__
    return False


def output_path(args: BuildArgs) -> Path:
    """--out, else <dataset_dir>/<env>.hdf5; refused if it is a folder or lies under a file."""
    out = Path(args.out) if args.out else dataset_dir() / f"{args.env}.hdf5"
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file, e.g. {out / args.env}.hdf5")
    if out.exists() and not args.overwrite:
        raise ValueError(f"{out} exists: replace it with --overwrite, or write to another --out")
    above = next(p for p in out.parents if p.exists())  # the nearest existing folder above
    if not above.is_dir():
        raise ValueError(f"cannot write {out}: {above} is a file, not a folder")
    bk.check_writable(out, "--out")  # a read-only file system: before the rollouts, not after
    return out


def build(args: BuildArgs) -> Path:
    short, recipe = parse_id(args.env)
    bk.check_flags(args, BUILD_CHECKS)
    bk.check_mujoco_gl()
    out = output_path(args)
    env_name, t0 = ENVS[short], time.monotonic()
    # One thread, as train(): the policy's batch is num_envs rows, so a second thread only waits
    # (with both cores busy, a 2-thread build of halfcheetah-medium-local ran over 20 min here).
    torch.set_num_threads(1)
    size = args.size or 1_000_000  # PAPER: D4RL MuJoCo sets hold 1M transitions
    meta = dict(
        env_id=args.env, gym_env=env_name, recipe=recipe, seed=args.seed, num_envs=args.num_envs
    )
    meta |= dict(gymnasium_version=gym.__version__, generator="otirl-min make_dataset.py (SAC)")
    if recipe == "random":
        data = rollout(env_name, None, size, args.seed, args.num_envs)
        meta["policy_sha256"] = "uniform"
    elif recipe == "medium-replay":
        entry = load_manifest(args.policy_dir, short)["medium_replay_buffer"]
        path = Path(args.policy_dir) / entry["file"]
        if not path.exists():
            raise FileNotFoundError(f"{path} not found (needed for {args.env})")
        if sha256(path) != entry["sha256"]:
            raise ValueError(f"{path} is corrupt: sha256 differs from the manifest")
        if args.size is not None and args.size > entry["size"]:
            raise ValueError(f"--size {args.size}: the medium-replay buffer holds {entry['size']}")
        with np.load(path) as z:
            data = {k: z[k][: args.size] for k in BUFFER_KEYS}
        data["timeouts"][-1] = data["terminals"][-1] == 0  # the buffer's last episode is cut
        meta["policy_sha256"] = entry["sha256"]
    else:
        entry = load_manifest(args.policy_dir, short)
        parts = ["medium", "expert"] if recipe == "medium-expert" else [recipe]
        chunks = []
        for j, part in enumerate(parts):  # PAPER: medium-expert = medium ++ expert
            actor = load_actor(Path(args.policy_dir) / entry[part]["file"], entry[part]["sha256"])
            chunks.append(rollout(env_name, actor, size, args.seed + 1000 * j, args.num_envs))
        data = {k: np.concatenate([c[k] for c in chunks]) for k in BUFFER_KEYS}
        meta["policy_sha256"] = ",".join(entry[p]["sha256"] for p in parts)
        meta["policy_train_step"] = ",".join(str(entry[p]["step"]) for p in parts)
    returns = episode_returns(data)
    meta |= dict(size=len(data["rewards"]), n_episodes=len(returns))
    meta |= dict(return_mean=float(returns.mean()), return_std=float(returns.std()))
    write_hdf5(out, data, meta)
    print(
        f"{out}: {meta['size']} transitions, {len(returns)} episodes, return "
        f"{returns.mean():.1f} +- {returns.std():.1f}, {out.stat().st_size / 2**20:.1f} MB, "
        f"{time.monotonic() - t0:.1f} s"
    )
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["train"]:
        train(tyro.cli(TrainArgs, args=argv[1:], prog="make_dataset.py train"))
    elif argv[:1] == ["export"]:
        export(tyro.cli(ExportArgs, args=argv[1:], prog="make_dataset.py export"))
    else:
        build(tyro.cli(BuildArgs, args=argv))


def cli(argv: list[str] | None = None) -> None:
    """main, with a user error printed as one line and exit code 2 (as tyro and the learners)."""
    try:
        main(argv)
    except (ValueError, FileNotFoundError, bk.UsageError) as e:  # the message, not a traceback
        print(f"make_dataset.py: error: {e}", file=sys.stderr)
        sys.exit(getattr(e, "exit_code", 2))  # 2, or bookkeeping's 1 for a full disk


if __name__ == "__main__":
    cli()
