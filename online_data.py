"""The online data side of otirl-min: MetaWorld 3 tasks as TemporalOT set them up, their
scripted-expert demos (collected once, cached as .npz) and the cost features the labelers compare
(paper §5.2, App. B). drqv2.py, the learner, imports it, as iql.py and rebrac.py import
offline_data.py for D4RL.

- Env (TemporalOT's setup): goal-observable MetaWorld v3 task, object and goal
  positions randomised per reset, horizon 125 raw steps (175 for basketball and lever-pull),
  action repeat 2 (63 / 88 agent steps), success = the success flag at the final step; pixels:
  84x84 RGB from TemporalOT's camera per task (corner images flipped upright), frame stack 3.
- Tasks: MetaWorld 3.1's v3 envs; the paper's -v2 names are aliases in name only (v3_task;
  TemporalOT ran its vendored MetaWorld v2 envs, and its own basketball-v3). The reset ranges
  are TemporalOT's: basketball's basket x is narrowed to TemporalOT's [-0.025, 0.025] here
  (MetaWorld 3.1 draws it in [-0.1, 0.1]); door-open-v3's ranges, goal offset and success test
  equal MetaWorld v2's. What still differs: MetaWorld 3's MuJoCo 3 physics and assets and its V3
  scripted policies.
- Seeding: each reset seeds the env itself (MetaWorld ignores reset(seed=...)); every episode's
  seed is drawn from its keys (seed_of: run seed and episode, or evaluation step and episode).
- Episodes: run_episode plays a policy for one episode and returns what the learner stores and
  the labeler needs; evaluate is PAPER's protocol (success = the flag at the final step).
- Demos: n per task from MetaWorld's V3 scripted policies, kept only if successful at the final
  step; seeded by the demo seed alone. A cache file that is not a valid demo file is refused with
  its name (delete it: it is collected again).
- Progress: dense_reference, the scripted expert's and a uniform-random policy's mean dense return
  per task (cached beside the demos), puts an evaluation's dense return on a 0-100 scale.
- Labeler: a finished episode's rewards, the oracle's success flags, MetaWorld's dense rewards
  (--reward dense, a capacity reference) or the labeled rewards against
  the best-matching demo (otirl_min.online_episode_rewards), scaled by the first episode's
  10 / sum|r| (PAPER App. B.1).
- Files: save_npz / load_npz (the demo cache, the learner's replay buffer). Errors on bad input
  are ValueError (the learner prints them in one line).

    >>> import online_data
    >>> env = online_data.MetaWorld("button-press-topdown-v3", pixels=False)
    >>> demos = online_data.load_demos("button-press-topdown-v3", 2, 0, "data/demos", frames=False)
"""

from __future__ import annotations

import ctypes
import difflib
import hashlib
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import otirl_min

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (before mujoco is imported)
# task -> (raw-step horizon, camera); PAPER: App. B, TemporalOT's setup: 175 steps for basketball
# and lever-pull, corner3 for door-open, push, window-open, corner4 for lever-pull, corner for the
# others.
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
# PAPER: App. B follows TemporalOT, whose custom basketball-v3 draws the basket (goal) x in
# [-0.025, 0.025]; MetaWorld 3.1's draws it in [-0.1, 0.1].
BASKETBALL_GOAL_X = 0.025


# ===== Environment =====
# MUJOCO_GL values gymnasium's MuJoCo renderer takes (exactly these), and the library the headless
# ones load through PyOpenGL, with its Debian/Ubuntu package.
RENDER_GL = ("egl", "osmesa", "glfw")
GL_LIBRARIES = {"egl": ("EGL", "libegl1"), "osmesa": ("OSMesa", "libosmesa6")}


def gl_library_found(name: str) -> bool:
    """Whether lib<name> loads as PyOpenGL loads it: lib<name>.so, else lib<name>.so.9 ... .0."""
    for file in [f"lib{name}.so", *(f"lib{name}.so.{i}" for i in reversed(range(10)))]:
        try:
            ctypes.CDLL(file)
            return True
        except OSError:
            continue
    return False


def check_rendering() -> None:
    """$MUJOCO_GL can render frames (pixels, ResNet-50 features, videos): a ValueError in one
    line, before any work, instead of PyOpenGL's NullFunctionError at the first renderer (and
    AttributeErrors from its half-built contexts)."""
    if not sys.platform.startswith("linux"):
        return
    gl = os.environ.get("MUJOCO_GL", "")
    if gl not in RENDER_GL:
        raise ValueError(f"MUJOCO_GL={gl} cannot render frames: gymnasium's MuJoCo renderer takes "
                         "egl or osmesa (headless) or glfw (a display)")  # fmt: skip
    if gl in GL_LIBRARIES and not gl_library_found(GL_LIBRARIES[gl][0]):
        lib, package = GL_LIBRARIES[gl]
        found = [g for g, (name, _) in GL_LIBRARIES.items() if g != gl and gl_library_found(name)]
        works = (f"use MUJOCO_GL={found[0]} (its lib{GL_LIBRARIES[found[0]][0]} is installed) or "
                 "glfw (a display)" if found else "no headless GL library is installed here: "
                 "MUJOCO_GL=glfw needs a display")  # fmt: skip
        raise ValueError(f"MUJOCO_GL={gl} needs lib{lib}, which is not installed here (Debian/"
                         f"Ubuntu: apt install {package}); {works}")  # fmt: skip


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
        if render:
            check_rendering()
        self.env = GOAL_OBSERVABLE[f"{task}-goal-observable"](render_mode=render)
        # PAPER: App. B (TemporalOT's setup), a new object and goal position every reset
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True  # drawn from the env's own RNG (seed()), not np.random
        self.env.max_path_length = max(self.env.max_path_length, self.horizon)
        if task == "basketball-v3":  # the reset vector's basket x, and the goal space's x
            reset, goal = self.env._random_reset_space, self.env.goal_space
            reset.low[3], reset.high[3] = -BASKETBALL_GOAL_X, BASKETBALL_GOAL_X
            goal.low[0], goal.high[0] = -BASKETBALL_GOAL_X, BASKETBALL_GOAL_X
        self.flip = camera.startswith("corner")  # MetaWorld's corner cameras render upside down
        if render:
            model = self.env.model  # fast software rendering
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
        self.dense_reward = 0.0  # MetaWorld's own (dense) reward of this agent step's raw steps
        for _ in range(ACTION_REPEAT):
            state, reward, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
            self.dense_reward += float(reward)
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


def v3_task(task: str) -> str:
    """The task's MetaWorld 3 name: the paper's -v2 names map to the -v3 ones (said once)."""
    if task.endswith("-v2") and f"{task[:-3]}-v3" in TASKS:
        print(f"online_data: {task} is MetaWorld 3's {task[:-3]}-v3 (the v2 names are gone)")
        task = f"{task[:-3]}-v3"
    if task not in TASKS:  # a typo of a -v2 name is matched as its -v3 name
        typed = f"{task[:-3]}-v3" if task.endswith("-v2") else task
        close = difflib.get_close_matches(typed, TASKS, n=3)
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        raise ValueError(f"unknown task {task!r}; {hint}choose one of {', '.join(TASKS)}")
    return task


def seed_of(*keys: int) -> int:
    """A 32-bit seed drawn from integer keys (numpy's SeedSequence)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


# ===== Episodes =====
def run_episode(env: MetaWorld, policy, seed: int, video: list | None = None) -> dict:
    """One episode of action = policy(observation, steps taken so far): observations (T + 1;
    pixels: the newest frame of each stack), actions, next states (224 frames with large_frames),
    success flags and MetaWorld's dense rewards of each step, "success" at the final step; video
    gets each step's frame."""
    obs, state = env.reset(seed)
    record = {"obs": [env.frames[-1] if env.pixels else obs], "act": [], "next": [], "succ": []}
    record["dense"] = []
    done, final_success = False, False
    while not done:
        action = policy(obs, len(record["act"]))
        obs, state, success, done, final_success = env.step(action)
        record["obs"].append(env.frames[-1] if env.pixels else obs)
        record["act"].append(action)
        record["next"].append(env.frame(224) if env.large_frames else state)
        record["succ"].append(success)
        record["dense"].append(env.dense_reward)
        if video is not None:
            video.append(env.frame().transpose(1, 2, 0))
    return {k: np.array(v) for k, v in record.items()} | {"success": final_success}


def evaluate(env: MetaWorld, policy, episodes: int, seed: int, step: int, gif=None,
             labeler=None, reference: dict | None = None) -> dict:  # fmt: skip
    """PAPER: success = the success flag at the final step, per episode. Beside it, per episode
    and averaged: MetaWorld's dense return (the task's own progress, which shows learning before
    any success), the steps with the success flag up, and with `labeler` the labeled return (the
    rewards the agent is trained on). Seeds from (seed, step, episode); gif: the first episode is
    written there (needs MetaWorld(video=True)); with `reference` (dense_reference) the dense
    return's progress from a random policy (0) to the scripted expert (100)."""
    rows, video = [], [] if gif else None
    for ep in range(episodes):
        episode = run_episode(env, policy, seed_of(seed, step, ep, 1), video if ep == 0 else None)
        row = {"success": float(episode["success"]), "dense": float(episode["dense"].sum()),
               "success_steps": float(episode["succ"].sum())}  # fmt: skip
        if labeler is not None:
            labeled = labeler(episode["next"], episode["succ"], episode["dense"])
            row["labeled"] = float(labeled.sum())
        rows.append(row)
    if video:
        import imageio  # comes with metaworld

        imageio.mimsave(gif, video, duration=0.1)
    mean = lambda k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    result = {"step": step, "success_rate": mean("success"), "dense_return": mean("dense"),
              "success_steps": mean("success_steps")}  # fmt: skip
    if labeler is not None:
        result["labeled_return"] = mean("labeled")
    if reference is not None:
        result["progress"] = task_progress(result["dense_return"], reference)
    return result | {"dense_returns": [r["dense"] for r in rows]}


# ===== Expert demos =====
def scripted_policy(task: str):
    import metaworld.policies as policies

    name = "Sawyer" + "".join(w.capitalize() for w in task[:-3].split("-")) + "V3Policy"
    return getattr(policies, name)()


def collect_demo(env: MetaWorld, seed: int) -> dict | None:
    """One scripted-expert episode of `horizon` raw steps, kept only if successful at the final
    step (PAPER: App. B, as TemporalOT's code). Every other state (and frame) before each
    action, from the reset one: ceil(horizon / 2) of them, matching action repeat 2."""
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


def demo_path(demo_dir: str, task: str, n_demos: int, demo_seed: int, frames: bool) -> Path:
    kind = "frames" if frames else "states"
    return Path(demo_dir) / f"{task}__seed{demo_seed}__{n_demos}__{kind}.npz"


def load_demos(task: str, n_demos: int, demo_seed: int, demo_dir: str, frames: bool) -> list[dict]:
    """The task's n_demos demos: from the .npz cache, or collected with demo_seed and cached.
    The training seed plays no part: every seed of a task learns from the same demos. frames:
    with each demo's 224x224 frames (for the ResNet-50 cost features)."""
    from importlib.metadata import version

    path = demo_path(demo_dir, task, n_demos, demo_seed, frames)
    if path.exists():
        return read_demos(path, task, n_demos, frames)
    env = MetaWorld(task, pixels=False, large_frames=frames)
    demos, attempt = [], 0
    while len(demos) < n_demos:
        if attempt >= 50 * n_demos:
            raise ValueError(
                f"the scripted {task} policy succeeded {len(demos)} of {attempt} times"
            )
        demo = collect_demo(env, seed=seed_of(demo_seed, 7, attempt))
        demos += [demo] if demo is not None else []
        attempt += 1
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{i}_{k}": v for i, d in enumerate(demos) for k, v in d.items()}
    versions = {p: version(p) for p in ("metaworld", "mujoco", "gymnasium")}
    versions |= {"seed": demo_seed, "attempts": attempt}
    arrays["meta"] = np.array(json.dumps(versions))
    save_npz(path, arrays)
    print(f"online_data: {len(demos)} demos of {task} ({attempt} attempts) cached in {path}")
    return demos


def labeler_demos(args) -> list[dict]:
    """The demos args.reward's labeler compares against (none for the oracle), with 224x224 frames
    for --cost-features resnet."""
    if args.reward in TRUE:
        return []
    frames = args.cost_features == "resnet"
    return load_demos(args.task, args.n_demos, args.demo_seed, args.demo_dir, frames=frames)


def read_demos(path: Path, task: str, n_demos: int, frames: bool) -> list[dict]:
    """A demo cache file, checked: readable, every demo's arrays there, of their shapes, finite.
    Anything else is refused in one line naming the file (delete it: it is collected again)."""
    rebuild = "delete it and it is collected again"
    z = load_npz(path, "demo file", rebuild)
    demos = [
        {k[len(f"{i}_") :]: v for k, v in z.items() if k.startswith(f"{i}_")}
        for i in range(n_demos)
    ]
    horizon = TASKS[task][0]
    shapes = {"states": (agent_horizon(task), 39), "actions": (horizon, 4)}
    shapes |= {"frames": (agent_horizon(task), 3, 224, 224)} if frames else {}
    for i, demo in enumerate(demos):
        for key, shape in shapes.items():
            x = demo.get(key)
            numbers = x is not None and x.dtype.kind in "fiu" and x.shape == shape
            if not (numbers and np.isfinite(x).all()):
                got = "missing" if x is None else f"{x.dtype} {x.shape}"
                raise ValueError(
                    f"{path}: demo {i}'s {key} must be finite numbers of shape {shape}, got "
                    f"{got}; {rebuild}"
                )
    return demos


def demos_hash(demos: list[dict]) -> str:
    """A content hash of the demos (a checkpoint records the demos it was trained on)."""
    h = hashlib.sha256()
    for demo in demos:
        for key in sorted(demo):
            h.update(f"{key}{demo[key].dtype}{demo[key].shape}".encode())
            h.update(np.ascontiguousarray(demo[key]).tobytes())
    return h.hexdigest()


def save_npz(path: Path, arrays: dict) -> None:
    """Compressed .npz, written to a per-process temporary file and renamed onto path."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:  # a file object: savez would append ".npz" to the .tmp name
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def load_npz(path: Path, what: str, fix: str) -> dict:
    """Every array of an .npz (data, never code: no pickle); a file that is missing, truncated,
    not a zip or pickled is a ValueError naming it, `what` it should be and the `fix`."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001  (all of them "unreadable")
        why = f"{type(e).__name__}: {str(e)[:100]}"
        raise ValueError(f"{path} is not a readable {what} ({why}); {fix}") from e


# ===== The progress scale: a uniform-random policy (0) to the scripted expert (100) =====
REFERENCE_EPISODES = 20  # per policy; the scale's ends are means over this many episodes


def dense_reference(task: str, demo_seed: int, demo_dir: str) -> dict:
    """The mean MetaWorld dense return per episode of the scripted expert and of a uniform-random
    policy, under the evaluation's resets and action repeat (the scale of `progress`). Computed
    once per (task, demo seed) from seeds of the demo seed alone and cached beside the demos."""
    path = Path(demo_dir) / f"{task}__seed{demo_seed}__dense_reference.json"
    if path.exists():
        return read_reference(path)
    env = MetaWorld(task, pixels=False)
    expert, rng = scripted_policy(task), np.random.default_rng(seed_of(demo_seed, 3))
    act_dim = env.env.action_space.shape[0]
    policies = {  # the expert acts on the state, as in collect_demo, once per agent step
        "expert": lambda obs, t: np.clip(expert.get_action(obs), -1.0, 1.0),
        "random": lambda obs, t: rng.uniform(-1.0, 1.0, act_dim),
    }
    reference = {"task": task, "demo_seed": demo_seed, "episodes": REFERENCE_EPISODES}
    for key, (name, policy) in enumerate(policies.items()):
        seeds = [seed_of(demo_seed, 8 + key, ep) for ep in range(REFERENCE_EPISODES)]
        returns = [float(run_episode(env, policy, s)["dense"].sum()) for s in seeds]
        reference[name] = float(np.mean(returns))
    env.close()
    if not reference["expert"] > reference["random"]:
        raise ValueError(f"{task}: the scripted expert's dense return {reference['expert']:.2f} "
                         f"is not above a random policy's {reference['random']:.2f}")  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(reference, indent=1) + "\n")
    os.replace(tmp, path)
    return reference


def read_reference(path: Path) -> dict:
    """A cached reference, checked: JSON with finite expert > random (else delete it: it is
    computed again)."""
    try:
        reference = json.loads(path.read_text())
        ends = [float(reference[k]) for k in ("expert", "random")]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a dense-return reference ({type(e).__name__}); "
                         "delete it and it is computed again") from e  # fmt: skip
    if not (np.isfinite(ends).all() and ends[0] > ends[1]):
        raise ValueError(f"{path}: expert {ends[0]} must be finite and above random {ends[1]}; "
                         "delete it and it is computed again")  # fmt: skip
    return reference


def task_progress(dense_return: float, reference: dict) -> float:
    """100 (dense - random) / (expert - random): 0 is a uniform-random policy, 100 the expert."""
    random, expert = reference["random"], reference["expert"]
    return 100.0 * (dense_return - random) / (expert - random)


# ===== Cost features =====
def state_features(states: np.ndarray) -> np.ndarray:
    """The 39-dim states with the goal zeroed (TemporalOT recorded demo states so): the goal is
    random per reset and says nothing about how close the agent is to the expert."""
    x = np.array(states, dtype=np.float64)
    x[:, GOAL_DIMS] = 0.0
    return x


Z_STD_FLOOR = 0.01  # state units (metres for positions): a demo-constant dim is not a blow-up


class StandardizedStates:
    """DEVIATION (--cost-features state-z): state_features z-scored per dimension with the demos'
    mean and std, the std floored at Z_STD_FLOOR, so that every dimension's cost is in units of
    the experts' own spread (raw-state cosine costs are tiny and barely discriminate). TemporalOT
    compares ResNet-50 features of frames instead, which cannot be had here."""

    def __init__(self, demo_states: list[np.ndarray]):
        x = np.concatenate([state_features(d) for d in demo_states])
        self.mean, self.std = x.mean(0), np.maximum(x.std(0), Z_STD_FLOOR)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return (state_features(states) - self.mean) / self.std


class ResNetFeatures:
    """PAPER: App. B.2, TemporalOT's frozen ImageNet ResNet-50 (conv1 .. layer4, eval mode) on
    224x224 frames, ImageNet-normalised, flattened to 2048 x 7 x 7 = 100352 dims. Only when
    torchvision and the IMAGENET1K_V1 weights are already on disk: nothing is downloaded."""

    def __init__(self):
        try:
            import torchvision
            from torchvision.models import ResNet50_Weights
        except Exception as e:  # noqa: BLE001  (ImportError, or torchvision built for another torch)
            raise ValueError(f"--cost-features resnet needs a working torchvision ({e})") from e
        weights = ResNet50_Weights.IMAGENET1K_V1
        file = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
        if not file.exists():
            raise ValueError(f"--cost-features resnet needs the ResNet-50 weights at {file}")
        net = torchvision.models.resnet50()
        net.load_state_dict(torch.load(file, weights_only=True))
        self.trunk = nn.Sequential(*list(net.children())[:-2]).eval()
        self.mean = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
        self.std = torch.tensor([0.229, 0.224, 0.225])[:, None, None]

    @torch.no_grad()
    def __call__(self, frames: np.ndarray) -> np.ndarray:
        x = (torch.as_tensor(frames, dtype=torch.float32) / 255.0 - self.mean) / self.std
        return self.trunk(x).flatten(1).double().numpy()


# ===== The rewards of an online episode =====
# The environment's own rewards, no labeler: the paper's oracle (the sparse success flag) and a
# capacity reference, MetaWorld's dense reward ("can this learner learn this task at all?").
TRUE = ("oracle", "dense")


class Labeler:
    """Rewards of a finished episode: the oracle's success flags, MetaWorld's dense rewards, or the
    labeled rewards against the best-matching demo, scaled by the first episode's 10 / sum|r|
    (kept in the checkpoint)."""

    def __init__(self, args, demos: list[dict], scale: float | None = None):
        self.reward, self.scale = args.reward, scale
        self.metric = getattr(args, "metric", "cosine")
        key = "frames" if args.cost_features == "resnet" else "states"
        self.features = {"resnet": ResNetFeatures, "state": lambda: state_features,
                         "state-z": lambda: StandardizedStates([d["states"] for d in demos])}[
            args.cost_features]()  # fmt: skip
        self.demos = [self.features(d[key]) for d in demos] if args.reward not in TRUE else []

    def __call__(self, next_states: np.ndarray, successes: np.ndarray, dense: np.ndarray
                 ) -> np.ndarray:  # fmt: skip
        """next_states (T, ...): the state (or 224 frame) after each step; reward t is labeled
        from state t + 1, TemporalOT's convention. successes, dense: MetaWorld's success flag and
        dense reward of each step (the oracle's and --reward dense's rewards)."""
        if self.reward == "oracle":
            return successes.astype(np.float32)
        if self.reward == "dense":
            return dense.astype(np.float32)
        raw = otirl_min.online_episode_rewards(self.features(next_states), self.demos, self.reward,
                                               self.metric)  # fmt: skip
        if self.scale is None:
            self.scale = otirl_min.first_episode_scale(raw)  # PAPER: App. B.1, fixed from now on
        return (self.scale * raw).astype(np.float32)


if __name__ == "__main__":  # python online_data.py TASK ...: the tasks' progress scales, as JSON
    import sys

    tasks = [v3_task(t) for t in sys.argv[1:]]
    print(json.dumps({t: dense_reference(t, 0, "data/demos") for t in tasks}, indent=1))
