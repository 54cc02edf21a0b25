"""Run bookkeeping shared by the learners (iql.py, rebrac.py, drqv2.py). It knows no algorithm:
a learner hands it flags, state_dicts, losses and scores, and it checks, writes and restores them.

API (in the order a learner meets it)
- RunFlags: the run flags read here (out, resume, overwrite, device, threads, log_every, track,
  wandb_project, wandb_entity); every learner's Args inherits them (dataclass inheritance, so
  tyro shows them in --help and dataclasses.asdict records them in configs and checkpoints).
  OfflineFlags adds what both offline learners share (env, dataset, reward, n_experts, metric,
  seed, steps, eval_*, deterministic); OFFLINE_CHECKS are their checks.
- UsageError: bad input, printed in one line with exit code 2 by `one_line_errors`; Diverged, a
  run whose losses went non-finite, one line with exit code 1. data_errors(errors): a block
  whose data-layer errors (default ValueError) become UsageErrors.
- check_flags(args, checks): the CHECKS-table pattern, {flag: (what it must be, test)}; AT_LEAST_1,
  POSITIVE and NON_NEGATIVE are the common entries. None (a preset not yet filled) is skipped.
- setup_device(args): --threads, then --device checked (one line for `cuda` on a CPU build,
  `tpu`, nonsense) before any data is loaded; CUDA determinism. autocast(args): --precision.
- seed_everything(seed); rng_state(device, sampler) / set_rng_state(state, device, sampler):
  torch, numpy, python (and CUDA, and a torch.Generator batch sampler) as checkpoint tensors.
- claim_run_dir(run_dir, args): the robustness rules of a run folder: one process per folder
  (an fcntl lock held until the process exits) and one configuration per folder (without
  --resume an existing run is refused unless --overwrite, which removes its files).
- atomic_write(path, write): write(tmp) then rename; tmp is `<name>.<pid>.tmp`, removed if the
  write fails.
- offline_info(args, rewards): --reward and --env checked (one line), the dataset's DatasetInfo;
  load_labeled(args, info, ckpts): the dataset and Labels (the rewards to train on, relabeled
  by --reward's labeler or on resume the checkpoints', their statistics and the data hash);
  pack_buffer / split_batch: the transitions as rows of one tensor (Buffer), and back.
- save_checkpoint(path, state, args) / load_checkpoint(path, args, unchecked): the state plus
  the run's config; loading refuses (one line) an unreadable file or other settings, except the
  flags that change no result (UNCHECKED, plus the learner's own); check_data_hash(ckpt, h, path).
- claim_and_resume(dirs, args, unchecked, prog): claim_run_dir on every run folder, then with
  --resume their checkpoints at one step (S stacked seeds write S single-seed run folders);
  seed_slice / seed_stack: seed k's part of a stacked state_dict, and back.
- check_finite(losses, step): at the log interval, stop with Diverged naming the step and loss.
- SeedRun, one seed's outputs: open_seed_run, restore (from checkpoints), log_scalars,
  evaluate_seed (offline_data's protocol and D4RL score), record_interval, save_seed_run (its
  checkpoint and summary.json), close_seed_run.
- new_progress(label_info), score_summary(...), write_summary(path, payload): what an offline
  run has done, its summary.json (strict JSON: NaN and inf are written as null).
- open_writer(run_dir, args, step): the TensorBoard writer (and, with --track, the W&B run that
  mirrors it, as CleanRL does); progress_bar(total, initial, desc): the tqdm bar.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import json
import math
import os
import random
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

# Flags that change no result: resuming with other values is allowed (each learner adds its own).
UNCHECKED = {"out", "resume", "overwrite", "device", "threads", "log_every"}
UNCHECKED |= {"track", "wandb_project", "wandb_entity"}
CHECKPOINT, SUMMARY, LOCK = "checkpoint.pt", "summary.json", ".lock"
PREVIOUS = "checkpoint.prev.pt"  # a stacked seed's checkpoint before its latest save


@dataclasses.dataclass
class RunFlags:
    """The flags of a run's bookkeeping, the same for every learner (none changes a result)."""

    out: str = "results"  # results root: each run writes its own folder below it
    resume: bool = False  # continue from the run's checkpoint (weights, optimizers, RNGs, step)
    overwrite: bool = False  # replace the run already in the run folder (default: refuse)
    device: str = "cpu"  # torch device
    threads: int = 1  # torch CPU threads (1 is fastest when the other cores are busy)
    log_every: int = 1000  # steps between loss logs and the non-finite check (a host sync each)
    track: bool = False  # mirror the TensorBoard scalars to Weights & Biases (pip extra 'wandb')
    wandb_project: str = "otirl-min"  # W&B project of --track
    wandb_entity: str | None = None  # W&B team or user of --track (None: your default)


@dataclasses.dataclass
class OfflineFlags(RunFlags):
    """The flags every offline learner shares: the data and its rewards, the seed, the budget."""

    env: str = "hopper-medium-v2"  # dataset id (D4RL, Minari or '<env>-<kind>-local')
    dataset: str | None = None  # HDF5 path (default: the id's file in the D4RL dataset dir)
    reward: Literal["oracle", "ot", "temporalOT", "segMatch", "minDist"] = "oracle"  # or true r
    n_experts: int = 1  # expert trajectories for the labelers (best-matching one per episode)
    metric: Literal["cosine", "euclidean"] = "cosine"  # state distance used by the labelers
    seed: int = 0  # seeds torch, numpy, python and the batch sampler
    steps: int = 1_000_000  # gradient updates
    eval_every: int | None = None  # updates between evaluations (None: 1e4 / AntMaze 5e4)
    eval_episodes: int | None = None  # episodes per evaluation (None: 10 / AntMaze 100)
    eval_max_steps: int | None = None  # cap on evaluation episode length (smoke tests only)
    deterministic: bool = True  # torch deterministic algorithms on CUDA (CPU kernels already are)


class UsageError(Exception):
    """A bad flag or a missing file: printed without a traceback by the command line."""

    exit_code = 2


class Diverged(UsageError):
    """A loss became NaN or infinite: the run stops instead of reporting nonsense."""

    exit_code = 1


class DiskFull(UsageError):
    """A write found no space left: one line naming the file (the files before it are intact)."""

    exit_code = 1


LOW_SPACE = 16 * 2**20  # bytes: a failed write with less than this free is a full disk


def no_space(error: Exception, folder: Path) -> bool:
    """Whether a failed write failed for want of space: ENOSPC / EDQUOT, or (torch.save reports
    a short write as a RuntimeError) another error with next to nothing free."""
    if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    try:
        return shutil.disk_usage(folder).free < LOW_SPACE
    except OSError:
        return False


@contextlib.contextmanager
def one_line_errors(prog: str):
    """The command line's error handling: a UsageError is one line on stderr, no traceback; so is
    Ctrl-C, which names the run folders and the command that resumes them (exit code 130)."""
    try:
        yield
    except UsageError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        folders = ", ".join(str(d) for d in _LOCKS) or "none yet"
        argv = sys.argv if "--resume" in sys.argv else [*sys.argv, "--resume"]
        print(f"\n{prog}: interrupted; last checkpoint in {folders}; continue with: python "
              f"{shlex.join(argv)}", file=sys.stderr)  # fmt: skip
        sys.exit(130)


@contextlib.contextmanager
def data_errors(errors: tuple[type[Exception], ...] = (ValueError,)):
    """The data layers' `errors` (a bad id, flag or file) raised in the block as a UsageError."""
    try:
        yield
    except errors as e:
        raise UsageError(str(e)) from e


# ===== Flags =====
PATH_FLAGS = ("out", "dataset", "demo_dir", "out_dir", "run_dir", "policy_dir")  # recorded_path


def recorded_path(path: str | None) -> str | None:
    """A path as run records keep it: one below the working directory relative to it (an absolute
    one there would name this machine's folders), any other as the user gave it."""
    if path is None or not os.path.isabs(path):
        return path
    try:
        return str(Path(path).relative_to(Path.cwd())) or "."
    except ValueError:
        return path


def config_of(args) -> dict:
    """The run's flags as summary.json, checkpoints and TensorBoard record them."""
    config = dataclasses.asdict(args)
    for name in PATH_FLAGS:
        if name in config:
            config[name] = recorded_path(config[name])
    return config


AT_LEAST_1 = (">= 1", lambda v: v >= 1)
POSITIVE = ("> 0 and finite", lambda v: 0 < v < math.inf)
NON_NEGATIVE = (">= 0 and finite", lambda v: 0 <= v < math.inf)
SEED = ("in [0, 2**32) (numpy's seed range)", lambda v: 0 <= v < 2**32)

_COUNTS = ["steps", "eval_every", "eval_episodes", "eval_max_steps", "n_experts", "threads"]
OFFLINE_CHECKS = dict.fromkeys([*_COUNTS, "log_every"], AT_LEAST_1)  # OfflineFlags' and RunFlags'
OFFLINE_CHECKS["seed"] = SEED


def check_flags(args, checks: dict) -> None:
    """Refuse values that would crash later or train on nonsense (NaN fails every test)."""
    for name, (must, ok) in checks.items():
        value = getattr(args, name)
        if value is not None and not ok(value):
            raise UsageError(f"--{name.replace('_', '-')} must be {must}, got {value}")


# ===== Device and seeds =====
# MuJoCo's accepted MUJOCO_GL values on Linux (mujoco/gl_context.py): others raise at import.
MUJOCO_GL = ("egl", "osmesa", "glx", "glfw", "", "enable", "enabled", "on", "true", "1")
MUJOCO_GL += ("disable", "disabled", "off", "false", "0")


def check_mujoco_gl() -> None:
    """$MUJOCO_GL in one line, before any work (MuJoCo raises at its first import)."""
    gl = os.environ.get("MUJOCO_GL")
    if gl is not None and gl.strip().lower() not in MUJOCO_GL and sys.platform.startswith("linux"):
        raise UsageError(f"MUJOCO_GL={gl} is not a value MuJoCo accepts: use egl or osmesa "
                         "(headless), glfw or glx (a display), or unset it")  # fmt: skip


def setup_device(args) -> None:
    """--threads, --device and $MUJOCO_GL, checked in one line before any data is loaded."""
    check_mujoco_gl()
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda"):
        # cuBLAS needs this set before CUDA starts for deterministic algorithms.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    try:
        torch.empty(1, device=args.device)
    except (RuntimeError, AssertionError) as e:  # unknown type, or not compiled in / no device
        why = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise UsageError(f"--device {args.device} is not usable here ({why})") from e
    if args.device.startswith("cuda") and getattr(args, "deterministic", False):
        torch.use_deterministic_algorithms(True)


def autocast(args):
    """--precision bf16: the networks' matmuls in bfloat16 (AMX on this CPU), with float32 master
    weights, outputs, losses and optimizer; fp32: a no-op context."""
    device = args.device.split(":")[0]
    return torch.autocast(device, dtype=torch.bfloat16, enabled=args.precision == "bf16")


def machine() -> dict:
    """The CPU a run or benchmark ran on (speeds differ ~2x between the machines used here)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        field = lambda name: next(x.split(":", 1)[1].strip() for x in lines if x.startswith(name))  # noqa: E731
        cpu, flags = field("model name"), field("flags").split()
    except (OSError, StopIteration):
        import platform

        cpu, flags = platform.processor() or platform.machine(), []
    bf16 = "AMX" if "amx_bf16" in flags else "AVX512-BF16" if "avx512_bf16" in flags else "none"
    isa = torch.backends.cpu.get_cpu_capability()  # the kernels torch picked: AVX512, AVX2, ...
    return {"cpu": cpu, "isa": isa, "native_bf16": bf16, "cores": os.cpu_count(),
            "torch": torch.__version__}  # fmt: skip


def machine_line() -> str:
    """machine() as the first line a benchmark prints."""
    m = machine()
    return (f"machine: {m['cpu']}, torch ISA {m['isa']}, native bf16 {m['native_bf16']}, "
            f"{m['cores']} cores, torch {m['torch']}")  # fmt: skip


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


def rng_state(device: str, sampler: torch.Generator | None = None) -> dict:
    """Every global RNG (and the batch sampler's) as checkpointable values."""
    np_name, np_keys, *np_rest = np.random.get_state()  # noqa: NPY002
    state = {
        "torch": torch.get_rng_state(),
        "numpy": (np_name, torch.as_tensor(np_keys.astype(np.int64)), *np_rest),
        "python": random.getstate(),
    }
    if sampler is not None:
        state["sampler"] = sampler.get_state()
    if device.startswith("cuda"):  # dropout and noise on the GPU draw from the CUDA generator
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: str, sampler: torch.Generator | None = None) -> None:
    torch.set_rng_state(state["torch"])
    np_name, np_keys, *np_rest = state["numpy"]
    np.random.set_state((np_name, np_keys.numpy().astype(np.uint32), *np_rest))  # noqa: NPY002
    random.setstate(state["python"])
    if sampler is not None:
        sampler.set_state(state["sampler"])
    if "cuda" in state and device.startswith("cuda"):
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


# ===== The run folder =====
_LOCKS: dict = {}  # run folder -> its open lock file: held until this process exits


def claim_run_dir(run_dir: Path, args) -> None:
    """Make `run_dir` this process's: lock it (a second process is refused), and refuse to mix
    two configurations in it (an existing run needs --resume, another --out or --overwrite)."""
    if getattr(args, "overwrite", False) and args.resume:
        raise UsageError("--resume continues a run and --overwrite replaces it: give one")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        key = run_dir.resolve()
        lock = _LOCKS.get(key) or open(run_dir / LOCK, "a")  # noqa: SIM115  (held open)
    except OSError as e:
        raise UsageError(f"--out: cannot use {run_dir} as a run folder ({e.strerror})") from e
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # again in this process: a no-op
    except OSError as e:
        lock.close()
        raise UsageError(
            f"{run_dir} is in use by another process; wait, or use another --out"
        ) from e
    _LOCKS[key] = lock
    files = [p for p in run_dir.iterdir() if p.name != LOCK]
    if getattr(args, "overwrite", False):
        for p in files:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    # A run is there once it saved (checkpoint.pt or summary.json); events alone are a run killed
    # before its first save, which a fresh start's purge_step=0 hides in TensorBoard.
    if getattr(args, "overwrite", False) or not any(
        p.name in (CHECKPOINT, PREVIOUS, SUMMARY) for p in files
    ):
        return
    if not args.resume:
        raise UsageError(
            f"{run_dir} already holds a run: continue it with --resume, write to another --out, "
            "or replace it with --overwrite"
        )
    elif not (run_dir / CHECKPOINT).exists() and not (run_dir / PREVIOUS).exists():
        raise UsageError(
            f"--resume: {run_dir} holds a run but no {CHECKPOINT}; replace it with --overwrite "
            "or write to another --out"
        )


def release_run_dirs() -> None:
    """Drop this process's run-folder locks (a process that trains again, e.g. a test)."""
    while _LOCKS:
        _LOCKS.popitem()[1].close()


def atomic_write(path: Path, write) -> None:
    """write(tmp), then rename onto path: a reader never sees a half-written file, and a failed
    write leaves path as it was and no tmp behind; tmp is per process, so writers never share it."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:
        if no_space(e, path.parent):
            raise DiskFull(f"cannot write {path}: no space left on its device; free some and "
                           "rerun (a learner: with --resume)") from e  # fmt: skip
        raise
    finally:
        tmp.unlink(missing_ok=True)


# ===== An offline run's dataset and the rewards its checkpoint records =====
@dataclasses.dataclass
class Labels:
    """The rewards an offline run trains on, as its checkpoint records them."""

    rewards: torch.Tensor  # (N,) on the CPU: the labeler's, or on resume the checkpoint's
    label_info: dict  # relabel()'s statistics (on resume: taken from the checkpoint)
    data_hash: str  # offline_data.dataset_hash of the loaded dataset, checked on resume


def offline_info(args, rewards: tuple):
    """--reward (one of the learner's `rewards`) and --env checked: the dataset's DatasetInfo."""
    import offline_data  # the offline learners' data layer (drqv2.py does not need it)

    if args.reward not in rewards:
        raise UsageError(f"unknown reward {args.reward!r}; choose from {', '.join(rewards)}")
    with data_errors():
        return offline_data.dataset_info(args.env)


def load_labeled(args, info, ckpts: list | None = None) -> tuple[dict, Labels]:
    """The dataset of --env / --dataset and its Labels: relabeled by --reward's labeler
    (otirl_min.relabel), or on resume the checkpoints' rewards, once the data are checked to be
    the ones they were trained on (content hash); a bad file is one line."""
    import offline_data
    import otirl_min

    rewards = None if ckpts is None else ckpts[0]["rewards"].numpy()
    label_info: dict = {"labeling_seconds": None}  # on resume: taken from the checkpoint
    with data_errors((ValueError, FileNotFoundError)):
        data = offline_data.load_dataset(args.env, args.dataset)
        if rewards is None:
            rewards, label_info = otirl_min.relabel(
                data, args.reward, info.domain, args.n_experts, args.metric, info.obs_dim,
                info.name, start_xy=info.start_xy,
            )  # fmt: skip
    if len(rewards) != len(data["rewards"]):
        raise UsageError(f"{len(rewards)} saved rewards for {len(data['rewards'])} transitions")
    labels = Labels(torch.as_tensor(rewards), label_info, offline_data.dataset_hash(data))
    for ckpt in ckpts or []:
        check_data_hash(ckpt, labels.data_hash, "the checkpoint")
    return data, labels


@dataclasses.dataclass
class Buffer:
    """An offline dataset as rows [obs, act, reward, mask, next_obs, *extra] of one float32 tensor
    on the device (batches are gathered there), with the state normalization it applied."""

    rows: torch.Tensor
    obs_mean: torch.Tensor  # zeros / ones without --normalize-states; evaluation uses them too
    obs_std: torch.Tensor
    labels: Labels


def pack_buffer(args, data: dict, labels: Labels, extra: tuple = ()) -> Buffer:
    """The rows of `data` with `labels`' rewards; mask = 1 − terminal (PAPER: bootstrap through
    timeouts, not terminals); with --normalize-states obs ← (obs − mean) / (std + 1e-3) (CORL)."""
    obs, next_obs = data["observations"], data["next_observations"]
    mean, std = np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32)
    if args.normalize_states:
        mean, std = obs.mean(0), obs.std(0) + 1e-3
    mask = 1.0 - data["terminals"]
    reward = labels.rewards.numpy()[:, None]
    cols = [(obs - mean) / std, data["actions"], reward, mask[:, None], (next_obs - mean) / std]
    rows = np.concatenate([*cols, *extra], 1).astype(np.float32)
    as_tensor = lambda x: torch.as_tensor(x, device=args.device)  # noqa: E731
    return Buffer(as_tensor(rows), as_tensor(mean), as_tensor(std), labels)


def split_batch(batch: torch.Tensor, obs_dim: int, act_dim: int) -> tuple:
    """Buffer rows (..., row) -> obs, act, reward, mask, next_obs, then the extra columns."""
    d, a = obs_dim, act_dim
    obs, act = batch[..., :d], batch[..., d : d + a]
    reward, mask = batch[..., d + a], batch[..., d + a + 1]
    next_obs, extra = batch[..., d + a + 2 : 2 * d + a + 2], batch[..., 2 * d + a + 2 :]
    return (obs, act, reward, mask, next_obs) + ((extra,) if extra.shape[-1] else ())


# ===== Checkpoints =====
def save_checkpoint(path: Path, state: dict, args, keep_previous: bool = False) -> None:
    """`state` (state_dicts, RNG states, progress, ...) plus the run's config, atomically. With
    keep_previous (stacked seeds, saved one after another) the one it replaces stays as PREVIOUS,
    so that a kill between two seeds' saves leaves every seed a checkpoint at one common step."""
    state = {**state, "config": config_of(args)}
    if keep_previous and path.exists():
        os.replace(path, path.with_name(PREVIOUS))
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: Path, args, unchecked: set = frozenset()) -> dict:
    """The checkpoint of a run to resume, refused (one line) if unreadable or made with other
    settings than `args` (the flags in UNCHECKED and `unchecked` change no result)."""
    try:
        ckpt = torch.load(path, weights_only=True, map_location=args.device)
        config = ckpt["config"]
    except Exception as e:  # truncated zip, unpickling error, missing keys: all "unreadable"
        raise UsageError(
            f"{path} is not a readable checkpoint ({type(e).__name__}: {str(e)[:120]}); "
            "delete it to start again, or run without --resume"
        ) from e
    now, free = config_of(args), UNCHECKED | set(unchecked)
    same = lambda old, new: old == new or (isinstance(old, list) and tuple(old) == new)  # noqa: E731
    diff = {
        k: (v, now.get(k)) for k, v in config.items() if k not in free and not same(v, now.get(k))
    }
    if diff:
        raise UsageError(f"--resume with settings that differ from the checkpoint's: {diff}")
    return ckpt


def claim_and_resume(dirs: list[Path], args: list, unchecked: set, prog: str) -> list | None:
    """Claim every run folder (one per stacked seed, with that seed's `args`; claim_run_dir), then
    with --resume their checkpoints, all at one step; None for a fresh start."""
    for d, a in zip(dirs, args, strict=True):
        claim_run_dir(d, a)
    saved = [[d / n for n in (CHECKPOINT, PREVIOUS) if (d / n).exists()] for d in dirs]
    if not args[0].resume or not any(saved):
        if args[0].resume:
            shown = ", ".join(map(str, dirs))
            print(f"{prog}: no checkpoint in {shown}: starting afresh", file=sys.stderr)
        return None
    if not all(saved):
        missing = [str(d) for d, s in zip(dirs, saved, strict=True) if not s]
        raise UsageError(f"--resume: no checkpoint in {missing}; resume those seeds on their own")
    # Each seed's checkpoints by step (the latest, and a stacked seed's previous one): resume at
    # the latest step every seed has (a kill between two seeds' saves leaves them one save apart).
    by_step = [{load_checkpoint(p, a, unchecked)["progress"]["step"]: p for p in paths}
               for paths, a in zip(saved, args, strict=True)]  # fmt: skip
    common = set.intersection(*(set(b) for b in by_step))
    if not common:
        steps = sorted({max(b) for b in by_step})
        raise UsageError(f"--resume: the seeds' checkpoints are at different steps {steps}")
    step = max(common)
    return [load_checkpoint(b[step], a, unchecked) for b, a in zip(by_step, args, strict=True)]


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


def check_data_hash(ckpt: dict, data_hash: str, path: Path, data: str = "dataset") -> None:
    """Refuse to resume on other data than the checkpoint's: `data` names it (dataset, demos)."""
    if ckpt.get("data_hash") != data_hash:
        raise UsageError(
            f"--resume: the {data} differ{'s' * (not data.endswith('s'))} from what {path} was "
            f"trained on (content hash); resume with the same {data}, or start a new run "
            "without --resume"
        )


def check_finite(losses: dict, step: int) -> None:
    """Stop a diverging run (call at the log interval: each check is a host sync)."""
    for name, value in losses.items():
        value = torch.as_tensor(value)
        if not torch.isfinite(value).all():
            shown = value.tolist() if value.dim() else value.item()
            raise Diverged(f"step {step}: {name} is {shown}, not finite; the run diverged")


# ===== One seed's run: its folder, outputs and progress =====
@dataclasses.dataclass
class SeedRun:
    """What one seed of an offline run writes and resumes (a run of S stacked seeds has S)."""

    args: object  # the run's flags, with this seed
    dir: Path  # its run folder
    gen: torch.Generator  # its batch sampler
    env: object  # its gymnasium evaluation env
    writer: SummaryWriter
    progress: dict  # step, history, timings: saved in the checkpoint
    started: float  # time.perf_counter() when the process started the run (for wall_seconds)


@dataclasses.dataclass
class OfflineRun:
    """An offline training run: its flags, dataset, agent and data, and each seed's outputs (a
    learner's Run adds `save`)."""

    args: object
    info: object  # offline_data.DatasetInfo
    agent: object
    buffer: Buffer
    seeds: list[SeedRun]  # S >= 1 stacked seeds


def run_dir(args, algo: str) -> Path:
    return Path(args.out) / f"{args.env}__{algo}__{args.reward}__{args.seed}"


def restore(ckpts: list, modules: dict, gens: list, device: str) -> list[dict]:
    """Resume from the seeds' checkpoints: each module's state (stacked over the seeds), the RNGs
    and batch samplers; returns each seed's progress."""
    for name, module in modules.items():
        module.load_state_dict(seed_stack([c[name] for c in ckpts]))
    for gen, ckpt in zip(gens, ckpts, strict=True):
        set_rng_state(ckpt["rng"], device, gen)
    return [c["progress"] for c in ckpts]


def open_seed_run(args, folder: Path, gen, env, progress: dict, started: float) -> SeedRun:
    progress["wall_before"] = progress["wall_seconds"]
    writer = open_writer(folder, args, progress["step"])
    return SeedRun(args, folder, gen, env, writer, progress, started)


def log_scalars(s: SeedRun, step: int, losses: dict, **charts) -> None:
    """TensorBoard: losses/<name> (host values of 0-d tensors) and charts/<name>."""
    for name, value in losses.items():
        s.writer.add_scalar(f"losses/{name}", float(value), step)
    for name, value in charts.items():
        s.writer.add_scalar(f"charts/{name}", value, step)


def evaluate_seed(s: SeedRun, info, policy, step: int) -> float:
    """The mean return of `policy` over --eval-episodes in the seed's env (offline_data's
    protocol), recorded with its D4RL normalized score in progress and TensorBoard: the score."""
    import offline_data

    a = s.args
    ret = float(np.mean(offline_data.evaluate(s.env, policy, a.eval_episodes, (a.seed, step),
                                              a.eval_max_steps)))  # fmt: skip
    score = offline_data.normalized_score(info, ret)
    s.progress["history"].append({"step": step, "normalized_score": score, "return": ret})
    log_scalars(s, step, {}, normalized_score=score, episodic_return=ret)
    return score


def record_interval(seeds: list, step: int, train_seconds: float, eval_seconds: float) -> None:
    """The step reached and the time spent since the last evaluation, in every seed's progress."""
    for s in seeds:
        s.progress["step"] = step
        s.progress["train_seconds"] += train_seconds
        s.progress["eval_seconds"] += eval_seconds


def save_seed_run(s: SeedRun, nets: dict, labels: Labels, algo: str, stacked: bool = False,
                  **extra) -> dict:  # fmt: skip
    """The seed's checkpoint (its networks and optimizers, RNGs, progress and the rewards it trains
    on) and summary.json, both atomically (`stacked`: keeping the previous checkpoint); returns
    the summary."""
    p = s.progress
    p["wall_seconds"] = p["wall_before"] + time.perf_counter() - s.started
    state = dict(nets, rng=rng_state(s.args.device, s.gen), progress=p)
    state.update(rewards=labels.rewards, data_hash=labels.data_hash)
    save_checkpoint(s.dir / CHECKPOINT, state, s.args, keep_previous=stacked)
    summary = score_summary(algo, s.args, p, **extra)
    write_summary(s.dir / SUMMARY, summary)
    return summary


def finished_summary(s: SeedRun) -> dict | None:
    """The summary.json of a seed that had finished before this process started (a finished run
    is read, not written again), else None."""
    try:
        summary = json.loads((s.dir / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    done = s.progress["step"] >= s.args.steps and summary.get("steps") == s.progress["step"]
    return summary if done else None


def close_seed_run(s: SeedRun) -> None:
    close_writer(s.writer, s.args)
    s.env.close()


# ===== Progress and summary.json =====
def new_progress(label_info: dict) -> dict:
    """What an offline run has done so far; label_info is kept as JSON text (a checkpoint holds
    no dicts of arbitrary objects)."""
    times = dict(train_seconds=0.0, eval_seconds=0.0, wall_seconds=0.0)
    labeling = label_info["labeling_seconds"]
    text = json.dumps(label_info, default=_jsonable)
    return dict(step=0, history=[], **times, labeling_seconds=labeling, label_info=text)


def score_summary(algo: str, args, progress: dict, **extra) -> dict:
    """An offline run's summary.json: scores per evaluation, avg4, timings, first losses."""
    scores = progress["history"]
    last4 = [s["normalized_score"] for s in scores[-4:]]
    train_s = progress["train_seconds"]
    return {
        "algo": algo,
        "env": args.env,
        "reward": args.reward,
        "seed": args.seed,
        "steps": progress["step"],
        "total_steps": args.steps,
        "normalized_scores": scores,
        "normalized_score_avg4": float(np.mean(last4)) if last4 else None,  # PAPER: last 4
        "normalized_score_last": last4[-1] if last4 else None,
        **extra,
        "labeling_seconds": progress["labeling_seconds"],
        "wall_seconds": progress["wall_seconds"],
        "train_seconds": train_s,
        "eval_seconds": progress["eval_seconds"],
        "updates_per_second": progress["step"] / train_s if train_s > 0 else None,
        "first_losses": progress.get("first_losses"),
        "label_info": json.loads(progress["label_info"]),
        "config": config_of(args),
        "torch": torch.__version__,
        "machine": machine(),
    }


def write_summary(path: Path, payload: dict) -> None:
    """summary.json as strict JSON: a NaN or infinite number is written as null."""
    text = json.dumps(_finite(payload), indent=2, default=_jsonable, allow_nan=False)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def _jsonable(x):
    return _finite(x.tolist()) if hasattr(x, "tolist") else str(x)


# ===== TensorBoard, W&B and the progress bar =====
def open_writer(run_dir: Path, args, step: int) -> SummaryWriter:
    """The run's TensorBoard writer (events after `step` are dropped on resume); with --track,
    first a W&B run that mirrors its scalars (CleanRL: wandb.init(sync_tensorboard=True))."""
    config = config_of(args)
    if getattr(args, "track", False):
        import wandb  # optional extra: pip install -e '.[wandb]'

        wandb.init(project=args.wandb_project, entity=args.wandb_entity, config=config,
                   name=run_dir.name, dir=str(run_dir), sync_tensorboard=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=step)
    if step == 0:
        table = "\n".join(f"|{k}|{v}|" for k, v in config.items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
    return writer


def close_writer(writer: SummaryWriter, args) -> None:
    writer.close()
    if getattr(args, "track", False):
        import wandb

        wandb.finish()


def check_tracking(args) -> None:
    """--track needs wandb installed and one run per process (checked before any work)."""
    if getattr(args, "track", False) and len(getattr(args, "seeds", None) or ()) > 1:
        raise UsageError("--track follows one run per process: use it without stacked --seeds")
    if getattr(args, "track", False):
        try:
            import wandb  # noqa: F401
        except ImportError as e:
            raise UsageError("--track needs wandb: pip install -e '.[wandb]'") from e


def progress_bar(total: int, initial: int, desc: str) -> tqdm:
    """tqdm, refreshed every second on a terminal and every minute in a log file."""
    return tqdm(
        total=total, initial=initial, desc=desc, mininterval=1 if sys.stderr.isatty() else 60
    )
