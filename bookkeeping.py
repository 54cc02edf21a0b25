"""Run bookkeeping, the same for every learner (iql.py, rebrac.py, drqv2.py): the run folder and
its lock, one rule for "the same settings", atomic writes, checkpoints that resume exactly,
summary.json, TensorBoard (and W&B with --track), flag checks and one-line errors.

It knows no dataset and no algorithm: a learner hands it flags, state_dicts, scores and losses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import json
import math
import os
import random
import re
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

# Flags that change no result: resuming with other values is allowed (each learner adds its own).
UNCHECKED = {"out", "resume", "overwrite", "device", "threads", "log_every"}
UNCHECKED |= {"track", "wandb_project", "wandb_entity"}
CHECKPOINT, SUMMARY, LOCK = "checkpoint.pt", "summary.json", ".lock"
PREVIOUS = "checkpoint.prev.pt"  # iql_stacked.py: a seed's checkpoint before its latest save
HASH = ".sha256"  # <checkpoint>.sha256: its content hash (see atomic_write)
# Every name a learner writes in its run folder (--overwrite removes these and nothing else):
# bookkeeping's files (all learners), TensorBoard's events, drqv2.py's replay buffers and
# --capture-video GIFs; each maybe with a content hash (.sha256) and as a write's per-process
# temporary (atomic_write, online_data.save_npz: <name>.<pid>.tmp).
LEARNER_FILE = re.compile(
    r"(checkpoint\.pt|checkpoint\.prev\.pt|summary\.json|events\.out\.tfevents\..+"
    r"|replay_\d+\.npz|eval_\d+\.gif)(\.sha256)?(\.\d+\.tmp)?"
)
TEMPORARY = re.compile(r".+\.\d+\.tmp")
LEARNER_FOLDERS = ("wandb",)  # --track: W&B's local files (wandb.init(dir=<run folder>))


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
    config = dataclasses.asdict(args)  # a path flag is any string flag holding an absolute path
    return {k: recorded_path(v) if isinstance(v, str) else v for k, v in config.items()}


AT_LEAST_1 = (">= 1", lambda v: v >= 1)
POSITIVE = ("> 0 and finite", lambda v: 0 < v < math.inf)
NON_NEGATIVE = (">= 0 and finite", lambda v: 0 <= v < math.inf)
SEED = ("in [0, 2**32) (numpy's seed range)", lambda v: 0 <= v < 2**32)

RUN_CHECKS = {"threads": AT_LEAST_1, "log_every": AT_LEAST_1}  # RunFlags' own


def check_choice(flag: str, value, choices: tuple) -> None:
    """A value outside `choices` (which tyro also enforces on the command line), in one line."""
    if value not in choices:
        raise UsageError(f"unknown {flag} {value!r}; choose from {', '.join(choices)}")


def check_flags(args, checks: dict) -> None:
    """Refuse values that would crash later or train on nonsense (NaN fails every test)."""
    for name, (must, ok) in checks.items():
        value = getattr(args, name)
        if value is not None and not ok(value):
            raise UsageError(f"--{name.replace('_', '-')} must be {must}, got {value}")


def check_writable(path: Path, flag: str) -> None:
    """Files can be written at `path` (a folder or a file, made later): a probe file is created
    and removed in its nearest existing folder, before any work. A read-only file system (which
    chmod cannot make for root) or a refusal is one line naming the place."""
    there = next(p for p in (path, *path.parents) if p.is_dir())
    probe = there / f".write-check.{os.getpid()}.tmp"
    try:
        probe.touch()
        probe.unlink()
    except OSError as e:
        why = "a read-only file system" if e.errno == errno.EROFS else e.strerror
        raise UsageError(
            f"{flag} {path}: cannot write in {there} ({why}); give another {flag}"
        ) from e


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


def setup_device(args, deterministic: bool = False) -> None:
    """--threads, --device and $MUJOCO_GL, checked in one line before any data is loaded;
    `deterministic`: torch's deterministic algorithms on CUDA (CPU kernels already are)."""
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
    if args.device.startswith("cuda") and deterministic:
        torch.use_deterministic_algorithms(True)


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


def run_folder(out: str, target: str, algo: str, reward: str, seed: int) -> Path:
    """The one name of a run's folder: <out>/<env or task>__<algo>__<reward>__<seed>/."""
    return Path(out) / f"{target}__{algo}__{reward}__{seed}"


def claim_run_dir(run_dir: Path, args, prog: str = "bookkeeping") -> None:
    """Make `run_dir` this process's: lock it (a second process is refused), and refuse to mix
    two configurations in it (an existing run needs --resume, another --out or --overwrite).
    --overwrite removes the learners' files only (LEARNER_FILE, LEARNER_FOLDERS), never follows
    a link, and refuses a run folder that is one; a killed write's temporary is removed."""
    overwrite = getattr(args, "overwrite", False)
    if overwrite and args.resume:
        raise UsageError("--resume continues a run and --overwrite replaces it: give one")
    if overwrite and run_dir.is_symlink():
        raise UsageError(
            f"--overwrite: {run_dir} is a symbolic link (to {os.readlink(run_dir)}), not a run "
            "folder; remove the link, or write to another --out"
        )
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
    # A learner's temporary in a folder this process now holds locked is a killed write's.
    left = [p for p in files if LEARNER_FILE.fullmatch(p.name) and TEMPORARY.fullmatch(p.name)]
    for p in left:
        p.unlink()
    if left:
        names = ", ".join(sorted(p.name for p in left))
        print(f"{prog}: note: removed {names} from {run_dir} (left by a killed write)",
              file=sys.stderr)  # fmt: skip
    files = [p for p in files if p not in left]
    if overwrite:
        files = remove_learner_files(run_dir, files, prog)
    # A run is there once it saved (checkpoint.pt or summary.json); events alone are a run killed
    # before its first save, which a fresh start's purge_step=0 hides in TensorBoard.
    if overwrite or not any(p.name in (CHECKPOINT, PREVIOUS, SUMMARY) for p in files):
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


def remove_learner_files(run_dir: Path, files: list[Path], prog: str) -> list[Path]:
    """--overwrite: remove the learners' files and folders from `files` (a link of such a name is
    unlinked, never followed); the others stay, named in a note. Returns those kept."""
    kept = []
    for p in files:
        if LEARNER_FILE.fullmatch(p.name) and (p.is_symlink() or not p.is_dir()):
            p.unlink()
        elif p.name in LEARNER_FOLDERS:
            p.unlink() if p.is_symlink() or not p.is_dir() else shutil.rmtree(p)
        else:
            kept.append(p)
    if kept:
        names = ", ".join(sorted(p.name for p in kept))
        print(f"{prog}: note: --overwrite kept {names} in {run_dir} (not a learner's files)",
              file=sys.stderr)  # fmt: skip
    return kept


def atomic_write(path: Path, write, hashed: bool = False, hash_file: bool = False) -> str | None:
    """write(tmp), then rename onto path: a reader never sees a half-written file, and a failed
    write leaves path as it was and no tmp behind; tmp is per process, so writers never share it.

    hashed: return the new file's sha256 (of the temporary, before the rename). hash_file: also
    record it in <path>.sha256, which check_hash verifies. The hash file is written (atomically)
    *before* the rename and lists two hashes, the new file's and the one of the file it replaces,
    and check_hash accepts either. So a kill at any point leaves a file whose hash is listed:
    before the hash file, the old pair; between the hash file and the rename, the old file (the
    second line); after, the new pair. Writing the hash after the rename instead would leave, after
    a kill between the two, a good new file beside the old hash: a good run refused as corrupt."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    digest = None
    try:
        write(tmp)
        if hashed or hash_file:
            digest = sha256(tmp)
        if hash_file:
            lines = [digest, known_hash(path) if path.exists() else None]
            text = "".join(f"{h}  {path.name}\n" for h in dict.fromkeys(lines) if h)
            atomic_write(hash_path(path), lambda t: t.write_text(text))
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:
        if isinstance(e, OSError) and e.errno == errno.EROFS:  # before no_space: 0 free there too
            raise UsageError(f"cannot write {path}: its file system is read-only") from e
        if no_space(e, path.parent):
            raise DiskFull(f"cannot write {path}: no space left on its device; free some and "
                           "rerun (a learner: with --resume)") from e  # fmt: skip
        raise
    finally:
        with contextlib.suppress(OSError):  # (unlink fails on a read-only file system)
            tmp.unlink(missing_ok=True)
    if digest is not None:
        _HASHES[os.path.abspath(path)] = digest
    return digest


# ===== Content hashes: a corrupt but readable checkpoint or replay file is refused =====
# Cost (measured on a busy AMD EPYC core, hashlib's sha256 of a file just written): 0.55 GB/s,
# 9 ms for a 5.4 MB IQL checkpoint (default widths, 1M rewards; its save takes 72 ms), 42 ms for
# a full 150k-transition drqv2 state replay of 24 MB (its compressed save: 3.7 s); once per save,
# and once per file on resume.
_HASHES: dict[str, str | None] = {}  # file -> its sha256 as this process wrote or checked it


def hash_path(path: Path) -> Path:
    return path.with_name(path.name + HASH)


def sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def known_hash(path: Path) -> str | None:
    """The sha256 of `path` as this process wrote or checked it (else read now); None for a file
    found corrupt (whose hash no hash file may list)."""
    key = os.path.abspath(path)
    if key not in _HASHES:
        _HASHES[key] = sha256(path)
    return _HASHES[key]


class Corrupt(UsageError):
    """A file's content is not what was written (its content hash), or it cannot be read: the
    `problem`, then the `fix`."""

    def __init__(self, path: Path, problem: str, fix: str):
        super().__init__(f"{problem}; {fix}")
        self.problem = problem
        _HASHES[os.path.abspath(path)] = None  # never listed as a good file's hash


def check_hash(path: Path, what: str, fix: str, recorded: list[str] | None = None,
               prog: str = "bookkeeping") -> None:  # fmt: skip
    """Refuse (Corrupt, one line naming `path`, `what` it should be and the `fix`) a file whose
    sha256 is not a recorded one: `recorded`, or those in <path>.sha256. A file without a recorded
    hash (written before hashes were kept) is used unchecked, with a note."""
    if recorded is None and hash_path(path).exists():
        try:
            recorded = [line.split()[0] for line in hash_path(path).read_text().splitlines()]
        except (OSError, IndexError, UnicodeDecodeError):
            recorded = ["unreadable"]
    if recorded is None:
        print(f"{prog}: note: {path} has no recorded content hash (written before hashes were "
              "kept): used unchecked", file=sys.stderr)  # fmt: skip
    try:
        digest = sha256(path)
    except OSError as e:
        raise Corrupt(path, f"{path} is not a readable {what} ({e.strerror})", fix) from e
    if recorded is not None and digest not in recorded:
        raise Corrupt(path, f"{path} is not a readable {what} (corrupt: its sha256 is not the one "
                      "recorded when it was written)", fix)  # fmt: skip
    _HASHES[os.path.abspath(path)] = digest


def save_arrays(path: Path, arrays: dict) -> str:
    """Compressed .npz (no pickle), atomically; returns its sha256 (check_hash's `recorded`)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: savez would append ".npz" to the .tmp name
            np.savez_compressed(f, **arrays)

    return atomic_write(path, write, hashed=True)


# ===== Settings: one rule for "the same run" =====
def changed_settings(recorded: dict, now: dict, unchecked: set, defaults: dict | None = None):
    """{flag: (recorded, now)} for each flag of `now` that changes results (not in UNCHECKED or
    `unchecked`) and whose recorded value differs. A flag the run did not record (added since)
    counts as its value in `defaults` (as the learner behaved before it existed), or as equal;
    a recorded flag that no longer exists is not compared. Values compare as JSON (tuple == list).
    Used by --resume (checkpoints), run_plan.py (summaries) and rebrac_grid.py."""
    as_json = lambda x: json.loads(json.dumps(x, default=str))  # noqa: E731
    recorded, now, defaults = as_json(recorded), as_json(now), as_json(defaults or {})
    free = UNCHECKED | set(unchecked)
    diff = {}
    for key, value in now.items():
        old = recorded.get(key, defaults.get(key, value))
        if key not in free and old != value:
            diff[key] = (old, value)
    return diff


# ===== Checkpoints and exact resume =====
def save_checkpoint(folder: Path, state: dict, args) -> None:
    """`state` (state_dicts, RNG states, progress, ...) plus the run's config, atomically, as
    <folder>/checkpoint.pt, with its content hash (atomic_write)."""
    path, state = folder / CHECKPOINT, {**state, "config": config_of(args)}
    atomic_write(path, lambda tmp: torch.save(state, tmp), hash_file=True)


def rename_hashed(path: Path, dst: Path) -> None:
    """Rename a file with a content hash (atomic_write's hash_file) onto `dst`, its hash with it.
    dst's hash file is written first, listing the file's hash and the one of the file at dst now
    (the rule of atomic_write): a kill between the two steps leaves both accepted."""
    lines = [known_hash(path), known_hash(dst) if dst.exists() else None]
    text = "".join(f"{h}  {dst.name}\n" for h in dict.fromkeys(lines) if h)
    atomic_write(hash_path(dst), lambda tmp: tmp.write_text(text))
    os.replace(path, dst)
    _HASHES[os.path.abspath(dst)] = _HASHES.pop(os.path.abspath(path))


CORRUPT_FIX = "start the run again with --overwrite, or write to another --out"


def read_checkpoint(path: Path, device: str, prog: str = "bookkeeping") -> dict:
    """A checkpoint's content, once its content hash is checked; Corrupt (one line) if it is not
    the file that was written or cannot be read."""
    check_hash(path, "checkpoint", CORRUPT_FIX, prog=prog)
    try:
        ckpt = torch.load(path, weights_only=True, map_location=device)
        ckpt["config"]  # noqa: B018  (a checkpoint without it is not one)
    except Exception as e:  # truncated zip, unpickling error, missing keys: all "unreadable"
        why = f"{type(e).__name__}: {str(e)[:120]}"
        raise Corrupt(path, f"{path} is not a readable checkpoint ({why})", CORRUPT_FIX) from e
    return ckpt


def check_settings(ckpt: dict, args, unchecked: set = frozenset()) -> dict:
    """Refuse (one line) a checkpoint made with other settings than `args` (changed_settings;
    `unchecked`: the learner's flags that change no result)."""
    diff = changed_settings(ckpt["config"], config_of(args), unchecked)
    if diff:
        raise UsageError(f"--resume with settings that differ from the checkpoint's: {diff}")
    return ckpt


def load_checkpoint(path: Path, args, unchecked: set = frozenset()) -> dict:
    """The checkpoint of a run to resume, refused (one line) if corrupt, unreadable or made with
    other settings than `args` (read_checkpoint, check_settings)."""
    return check_settings(read_checkpoint(path, args.device), args, unchecked)


def claim_and_resume(folder: Path, args, unchecked: set, prog: str) -> dict | None:
    """Claim the run folder (claim_run_dir), then with --resume its checkpoint (load_checkpoint);
    None for a fresh start. (iql_stacked.py's seeds: its claim_and_resume_seeds.)"""
    claim_run_dir(folder, args, prog)
    path = folder / CHECKPOINT
    if args.resume and not path.exists() and (folder / PREVIOUS).exists():
        raise UsageError(
            f"--resume: {folder} holds only {PREVIOUS}, a stacked run's (killed between two "
            "seeds' saves): resume it with iql_stacked.py, which wrote it"
        )
    if not args.resume or not path.exists():
        if args.resume:
            print(f"{prog}: no checkpoint in {folder}: starting afresh", file=sys.stderr)
        return None
    return check_settings(read_checkpoint(path, args.device, prog), args, unchecked)


def check_data_hash(ckpt: dict, data_hash: str, path: Path, differs: str = "the dataset differs"):
    """Refuse to resume on other data than the checkpoint's; `differs` says which data differ."""
    if ckpt.get("data_hash") != data_hash:
        raise UsageError(
            f"--resume: {differs} from what {path} was trained on (content hash); resume with "
            "the same data, or start a new run without --resume"
        )


def check_finite(losses: dict, step: int) -> None:
    """Stop a diverging run (call at the log interval: each check is a host sync)."""
    for name, value in losses.items():
        value = torch.as_tensor(value)
        if not torch.isfinite(value).all():
            shown = value.tolist() if value.dim() else value.item()
            raise Diverged(f"step {step}: {name} is {shown}, not finite; the run diverged")


# ===== Progress (kept in the checkpoint) and summary.json =====
def new_progress(**extra) -> dict:
    """A run's progress at step 0: its evaluations (history), its times, and the learner's extra
    entries (JSON-able values: a checkpoint holds no arbitrary objects)."""
    return dict(step=0, history=[], train_seconds=0.0, eval_seconds=0.0, wall_seconds=0.0, **extra)


def run_times(progress: dict) -> dict:
    """summary.json's times of a run (seconds, updates per second of training) and its first
    losses (same seed, same first losses)."""
    p, train_s = progress, progress["train_seconds"]
    return dict(wall_seconds=p["wall_seconds"], train_seconds=train_s,
                eval_seconds=p["eval_seconds"],
                updates_per_second=p["step"] / train_s if train_s > 0 else None,
                first_losses=p.get("first_losses"))  # fmt: skip


def summary(args, *, algo: str, env: str, reward: str, seed: int, steps: int, total_steps: int,
            scores: list[dict], **extra) -> dict:  # fmt: skip
    """A run's summary.json: the keys every learner writes (results.py reads these), then the
    learner's `extra`, then its config and machine. scores: [{"step", "normalized_score"}, ...]."""
    last4 = [s["normalized_score"] for s in scores[-4:]]
    head = dict(algo=algo, env=env, reward=reward, seed=seed, steps=steps, total_steps=total_steps)
    return {
        **head,
        "normalized_scores": scores,
        "normalized_score_avg4": float(np.mean(last4)) if last4 else None,  # PAPER: last 4
        **extra,
        "config": config_of(args),
        "torch": torch.__version__,
        "machine": machine(),
    }


def write_summary(folder: Path, payload: dict) -> None:
    """<folder>/summary.json as strict JSON: a NaN or infinite number is written as null."""
    text = json.dumps(_finite(payload), indent=2, default=jsonable, allow_nan=False)
    atomic_write(folder / SUMMARY, lambda tmp: tmp.write_text(text))


def finished_summary(folder: Path, step: int, total_steps: int) -> dict | None:
    """The summary.json of a run that had finished (at `step`, its checkpoint's) before this
    process started: a finished run is read, not written again; else None."""
    try:
        done = json.loads((folder / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    return done if step >= total_steps and done.get("steps") == step else None


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def jsonable(x):
    """An array or tensor as the JSON summary.json writes (a list, NaN and inf as null)."""
    return _finite(x.tolist()) if hasattr(x, "tolist") else str(x)


# ===== TensorBoard, W&B and the progress bar =====
class RunWriter:
    """The run's TensorBoard writer, opened at its first use (a SummaryWriter's methods): a run
    that logs nothing (--resume of a finished run) writes nothing in its folder, no events file
    and no W&B run."""

    def __init__(self, run_dir: Path, args, step: int):
        self.run_dir, self.args, self.step, self.writer = run_dir, args, step, None

    def __getattr__(self, name: str):  # add_scalar, add_text, flush, ...
        if self.writer is None:
            self.writer = self._open()
        return getattr(self.writer, name)

    def _open(self) -> SummaryWriter:
        config = config_of(self.args)
        if self.args.track:
            import wandb  # optional extra: pip install -e '.[wandb]'

            wandb.init(project=self.args.wandb_project, entity=self.args.wandb_entity,
                       config=config, name=self.run_dir.name, dir=str(self.run_dir),
                       sync_tensorboard=True)  # fmt: skip
        writer = SummaryWriter(str(self.run_dir), purge_step=self.step)
        if self.step == 0:
            table = "\n".join(f"|{k}|{v}|" for k, v in config.items())
            writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        return writer

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            if self.args.track:
                import wandb

                wandb.finish()


def open_writer(run_dir: Path, args, step: int) -> RunWriter:
    """The run's TensorBoard writer (events after `step` are dropped on resume), opened at its
    first use; with --track, first a W&B run that mirrors its scalars (CleanRL:
    wandb.init(sync_tensorboard=True))."""
    return RunWriter(run_dir, args, step)


def close_writer(writer: RunWriter, args) -> None:
    writer.close()


def log_scalars(writer: RunWriter, step: int, losses: dict, **charts) -> None:
    """TensorBoard: losses/<name> (host values of 0-d tensors) and charts/<name>."""
    for name, value in losses.items():
        writer.add_scalar(f"losses/{name}", float(value), step)
    for name, value in charts.items():
        writer.add_scalar(f"charts/{name}", value, step)


def check_tracking(args, runs: int = 1) -> None:
    """--track needs wandb installed and one run per process (checked before any work)."""
    if args.track and runs > 1:
        raise UsageError("--track follows one run per process: use it without stacked --seeds")
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError as e:
            raise UsageError("--track needs wandb: pip install -e '.[wandb]'") from e


def progress_bar(total: int, initial: int, desc: str) -> tqdm:
    """tqdm, refreshed every second on a terminal and every minute in a log file."""
    return tqdm(
        total=total, initial=initial, desc=desc, mininterval=1 if sys.stderr.isatty() else 60
    )
