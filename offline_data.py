"""The offline data path of otirl-min: D4RL, Minari and local datasets, their evaluation envs and
D4RL normalized scores (paper §5.1). The reward labelers themselves live in otirl_min.py.

The paper's offline experiments start from D4RL datasets: 9 MuJoCo-v2, 8 Adroit-v1 and 6
AntMaze-v2 ones. We read D4RL's HDF5 files with h5py only (no d4rl, gym or mujoco-py) and rebuild
`d4rl.qlearning_dataset` as OTR used it. The optional packages (minari, gymnasium-robotics) are
imported where they are used.

Evaluation envs (make_env): gymnasium's MuJoCo `-v5` envs; Adroit in gymnasium-robotics'
`AdroitHand*-v1` with D4RL's reward and termination (D4RLAdroit); D4RL's AntMaze files in a
D4RL-frame AntMaze (D4RLAntMaze), Minari's AntMaze data in the env they were recorded in. The
Adroit wrapper, the D4RL-frame AntMaze and the AntMaze geometry live in offline_envs.py.

    >>> import offline_data
    >>> data = offline_data.load_dataset("hopper-medium-replay-local")  # built here if missing
    >>> info = offline_data.dataset_info("hopper-medium-replay-local")
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch

from offline_envs import (
    ADROIT_TASKS,
    D4RLAdroit,
    import_robotics,
    make_d4rl_antmaze,
    minari_start_xy,
)
from otirl_min import REWARDS

D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/"


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """What one dataset id resolves to: the file, its evaluation env and its reference returns."""

    name: str
    domain: str  # "mujoco" | "adroit" | "antmaze"
    env_name: str  # gymnasium id used for evaluation
    ref_min: float  # returns of normalized score 0 and 100 (D4RL's, or Minari's metadata)
    ref_max: float
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    filename: str | None  # file name in dataset_dir(); None for Minari datasets
    url: str | None  # official D4RL download URL; None for local and Minari datasets
    minari_id: str | None = None  # set for datasets read from the local Minari store
    maze: str | None = None  # AntMaze: "umaze" | "medium" | "large" (offline_envs.D4RL_MAZES)
    # AntMaze: the evaluation start in the dataset's own frame (select_experts' expert rule);
    # D4RL's frame (0, 0), Minari's gymnasium-robotics frame minari_start_xy(maze).
    start_xy: tuple[float, float] = (0.0, 0.0)


# env: (domain, gymnasium evaluation id, obs dim, act dim, horizon = d4rl's max_episode_steps).
ENVS = {
    "hopper": ("mujoco", "Hopper-v5", 11, 3, 1000),
    "halfcheetah": ("mujoco", "HalfCheetah-v5", 17, 6, 1000),
    "walker2d": ("mujoco", "Walker2d-v5", 17, 6, 1000),
    "pen": ("adroit", "AdroitHandPen-v1", 45, 24, 100),
    "door": ("adroit", "AdroitHandDoor-v1", 39, 28, 200),
    "hammer": ("adroit", "AdroitHandHammer-v1", 46, 26, 200),
    "relocate": ("adroit", "AdroitHandRelocate-v1", 39, 30, 200),
    # AntMaze: these gymnasium-robotics ids only evaluate Minari datasets whose stored env spec is
    # missing (make_env); D4RL's files evaluate in D4RLAntMaze, in D4RL's frame.
    "antmaze-umaze": ("antmaze", "AntMaze_UMaze-v4", 29, 8, 700),
    "antmaze-umaze-diverse": ("antmaze", "AntMaze_UMaze-v4", 29, 8, 700),
    "antmaze-medium-play": ("antmaze", "AntMaze_Medium-v4", 29, 8, 1000),
    "antmaze-medium-diverse": ("antmaze", "AntMaze_Medium_Diverse_GR-v4", 29, 8, 1000),
    "antmaze-large-play": ("antmaze", "AntMaze_Large-v4", 29, 8, 1000),
    "antmaze-large-diverse": ("antmaze", "AntMaze_Large_Diverse_GR-v4", 29, 8, 1000),
}
# PAPER: D4RL normalized scores, with REF_MIN/MAX_SCORE of d4rl/infos.py (v1/v2 MuJoCo copy the
# -random-v0 entries, Adroit v1 copies -human-v0); every AntMaze set is 0..1 (success).
D4RL_REF = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
    **{k: (0.0, 1.0) for k in ENVS if k.startswith("antmaze")},
}

# D4RL id -> (env, path under D4RL_URL); the file keeps D4RL's own name (the last part of the URL).
_MAZE = "Ant_maze_{}_noisy_multistart_{}_multigoal_{}_sparse"
_ANTMAZE = {  # D4RL's env configs: umaze False/False, *-play True/False, *-diverse True/True
    "antmaze-umaze": ("u-maze", False, False),
    "antmaze-umaze-diverse": ("u-maze", True, True),
    "antmaze-medium-play": ("big-maze", True, False),
    "antmaze-medium-diverse": ("big-maze", True, True),
    "antmaze-large-play": ("hardest-maze", True, False),
    "antmaze-large-diverse": ("hardest-maze", True, True),
}
_MAZE_OF = {"u-maze": "umaze", "big-maze": "medium", "hardest-maze": "large"}  # D4RL's names
_MUJOCO_SETS = ("random", "medium", "medium-replay", "medium-expert", "expert")
D4RL_FILES = {
    **{
        f"{e}-{s}-v2": (e, f"gym_mujoco_v2/{e}_{s.replace('-', '_')}-v2.hdf5")
        for e in ("hopper", "halfcheetah", "walker2d")
        for s in _MUJOCO_SETS
    },
    **{
        f"{e}-{s}-v1": (e, f"hand_dapg_v1/{e}-{s}-v1.hdf5")
        for e in ADROIT_TASKS
        for s in ("human", "cloned", "expert")
    },
    # v0 Adroit / AntMaze: the versions OTR's own sweeps used.
    **{f"{e}-human-v0": (e, f"hand_dapg/{e}-v0_demos_clipped.hdf5") for e in ADROIT_TASKS},
    **{f"{e}-cloned-v0": (e, f"hand_dapg/{e}-demos-v0-bc-combined.hdf5") for e in ADROIT_TASKS},
    **{f"{k}-v2": (k, f"ant_maze_v2/{_MAZE.format(*m)}_fixed.hdf5") for k, m in _ANTMAZE.items()},
    **{f"{k}-v0": (k, f"ant_maze_new/{_MAZE.format(*m)}.hdf5") for k, m in _ANTMAZE.items()},
}
# The paper's table names datasets without a version: "hopper-medium" is hopper-medium-v2, etc.
_ALIASES = {k.rsplit("-", 1)[0]: k for k in D4RL_FILES if k.endswith(("-v2", "-v1"))}
# make_dataset.py writes these D4RL-format files itself (no download possible).
LOCAL_IDS = [f"{e}-{s}-local" for e in ("hopper", "halfcheetah", "walker2d") for s in _MUJOCO_SETS]
# Minari id -> env. MuJoCo sets were regenerated on the v5 envs (not D4RL's data, no
# medium-replay/-expert); Adroit and AntMaze are D4RL ports (AntMaze regenerated).
MINARI_IDS = {
    **{
        f"mujoco/{e}/{s}-v0": e
        for e in ("hopper", "halfcheetah", "walker2d")
        for s in ("simple", "medium", "expert")
    },
    **{f"D4RL/{e}/{s}-v2": e for e in ADROIT_TASKS for s in ("human", "cloned", "expert")},
    **{f"D4RL/antmaze/{k[8:]}-v1": k for k in _ANTMAZE},
}


def dataset_dir() -> Path:
    """Where D4RL files live: $D4RL_DATASET_DIR, else ~/.d4rl/datasets (d4rl's own default)."""
    return Path(os.environ.get("D4RL_DATASET_DIR", "~/.d4rl/datasets")).expanduser()


def _info(name: str, env: str, filename=None, url=None, minari_id=None) -> DatasetInfo:
    domain, env_name, obs_dim, act_dim, horizon = ENVS[env]
    ref_min, ref_max = D4RL_REF[env]
    info = DatasetInfo(
        name,
        domain,
        env_name,
        ref_min,
        ref_max,
        obs_dim,
        act_dim,
        horizon,
        filename,
        url,
        minari_id,
    )
    if domain != "antmaze":
        return info
    maze = _MAZE_OF[_ANTMAZE[env][0]]
    if minari_id is not None:
        return dataclasses.replace(info, maze=maze, start_xy=minari_start_xy(maze))
    return dataclasses.replace(info, env_name=f"D4RLAntMaze-{maze}", maze=maze)


def _minari_refs(info: DatasetInfo) -> DatasetInfo:
    """Use the ref_min_score / ref_max_score of a local Minari dataset's metadata when present."""
    try:
        from minari.storage import get_dataset_path

        meta_file = Path(get_dataset_path(info.minari_id)) / "data" / "metadata.json"
        meta = json.loads(meta_file.read_text())
    except (ImportError, OSError, ValueError):
        return info
    if meta.get("ref_min_score") is None or meta.get("ref_max_score") is None:
        # DEVIATION: without Minari reference scores the normalized score falls back to D4RL's
        # references of the same env, which do not strictly apply to regenerated MuJoCo data.
        return info
    return dataclasses.replace(
        info, ref_min=float(meta["ref_min_score"]), ref_max=float(meta["ref_max_score"])
    )


def dataset_info(env: str) -> DatasetInfo:
    """Resolve a dataset id (D4RL, version-less alias, "-local" or Minari) to its DatasetInfo."""
    name = _ALIASES.get(env, env)
    if name in D4RL_FILES:
        key, rel = D4RL_FILES[name]
        return _info(name, key, filename=rel.rsplit("/", 1)[1], url=D4RL_URL + rel)
    if name in LOCAL_IDS:
        return _info(name, name.split("-", 1)[0], filename=f"{name}.hdf5")
    if name in MINARI_IDS:
        return _minari_refs(_info(name, MINARI_IDS[name], minari_id=name))
    known = known_ids()
    close = difflib.get_close_matches(env, known, n=3)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    raise ValueError(
        f"unknown dataset id {env!r}; {hint}known ids: D4RL's (also without the version, e.g. "
        f"hopper-medium-replay), <env>-<kind>-local and Minari's ({len(known)} in all: "
        "python -c 'import offline_data; print(offline_data.known_ids())')"
    )


def known_ids() -> list[str]:
    """Every dataset id dataset_info accepts (D4RL ones also without their version)."""
    return sorted(D4RL_FILES) + LOCAL_IDS + sorted(MINARI_IDS)


def normalized_score(info: DatasetInfo, mean_return: float) -> float:
    """PAPER: §5.1, D4RL's normalized score 100 (R - REF_MIN) / (REF_MAX - REF_MIN).

    DEVIATION: the paper scores D4RL's mujoco-py envs (Hopper-v3 etc.); we evaluate in gymnasium's
    MuJoCo-3 `-v5` envs and gymnasium-robotics' Adroit/AntMaze and score them with D4RL's reference
    returns, which were measured on the old envs (the dynamics are close, not identical).
    """
    return 100.0 * (mean_return - info.ref_min) / (info.ref_max - info.ref_min)


def _download(url: str, dest: Path, timeout: float = 5.0) -> str | None:
    """Try once to fetch `url` to `dest`; return None on success, else the reason it failed."""
    import urllib.request

    tmp = dest.with_name(f"{dest.name}.{os.getpid()}.part")  # concurrent runs never share it
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        with (
            urllib.request.urlopen(url, timeout=timeout) as src,
            open(tmp, "wb") as out,
        ):
            while chunk := src.read(1 << 20):
                out.write(chunk)
        tmp.replace(dest)
        return None
    except Exception as e:  # noqa: BLE001  (any network/disk failure means "not available")
        tmp.unlink(missing_ok=True)
        return f"{type(e).__name__}: {e}"


def _find_file(info: DatasetInfo) -> Path:
    folder = dataset_dir()
    file = folder / info.filename
    if file.exists():
        return file
    where = f"{folder} ($D4RL_DATASET_DIR, else ~/.d4rl/datasets)"
    if info.url is None:  # a "-local" id: make_dataset.py builds it here and now
        return _build_local(info.name)
    reason = _download(info.url, file)
    if reason is None:
        return file
    env, dset = info.name.split("-", 1)[0], info.name.split("-", 1)[1].rsplit("-", 1)[0]
    local = f"{env}-{dset}-local" if f"{env}-{dset}-local" in LOCAL_IDS else None
    build = f"python make_dataset.py --env {local or 'hopper-medium-replay-local'}" + (
        "" if local else " (make_dataset.py builds MuJoCo datasets only)"
    )
    raise FileNotFoundError(
        f"dataset file {info.filename!r} for {info.name!r} not found in {where}, and the "
        f"download from {info.url} failed ({reason}). Put the file there, pass --dataset PATH "
        f"to any D4RL-format HDF5 file, or build a local D4RL-format dataset: {build}"
    )


# Seconds to build each local recipe, measured for hopper on one core (docs/data.md).
LOCAL_BUILD_SECONDS = {"random": 92, "medium": 147, "medium-replay": 1, "expert": 119}
LOCAL_BUILD_SECONDS["medium-expert"] = 249


MAKE_DATASET = Path(__file__).resolve().with_name("make_dataset.py")
MANIFEST = Path(__file__).resolve().with_name("policies") / "manifest.json"


def local_recipe(name: str) -> dict:
    """What make_dataset.py's recipe writes into a "-local" file's metadata: its size, seed and
    behaviour policy's sha256 (from policies/manifest.json, read as data)."""
    env, recipe = name.split("-", 1)[0], name.split("-", 1)[1].rsplit("-", 1)[0]
    entry = json.loads(MANIFEST.read_text())[env]
    if recipe == "random":
        return {"size": 1_000_000, "seed": 0, "policy_sha256": "uniform"}
    if recipe == "medium-replay":
        buffer = entry["medium_replay_buffer"]
        return {"size": buffer["size"], "seed": 0, "policy_sha256": buffer["sha256"]}
    parts = ["medium", "expert"] if recipe == "medium-expert" else [recipe]
    sha = ",".join(entry[p]["sha256"] for p in parts)
    return {"size": 1_000_000 * len(parts), "seed": 0, "policy_sha256": sha}


def check_local_recipe(file: Path, name: str) -> None:
    """Refuse (one line) a cached "-local" file that another make_dataset.py command made (say a
    --size 100 build over the cached file): its metadata must be the recipe's."""
    import h5py

    try:
        with h5py.File(file, "r") as f:
            meta = dict(f["metadata"].attrs) if "metadata" in f else {}
    except OSError:
        return  # unreadable: _read_hdf5 says so
    want = local_recipe(name)
    differs = {k: (meta.get(k), v) for k, v in want.items() if meta.get(k) != v}
    if differs:
        shown = ", ".join(f"{k} {a} (file) vs {b} (recipe)" for k, (a, b) in differs.items())
        raise ValueError(
            f"{file} is not {name} as its recipe builds it ({shown}): rebuild it with "
            f"`python make_dataset.py --env {name} --overwrite`, or train on it as it is with "
            "--dataset"
        )


def build_command(name: str, out: Path) -> list[str]:
    """The make_dataset.py command line that builds the "-local" dataset `name` into `out`."""
    return [sys.executable, str(MAKE_DATASET), "--env", name, "--out", str(out)]


def _build_local(name: str) -> Path:
    """Build a missing "-local" dataset by running make_dataset.py as a command (it imports this
    module, not the other way round: the data layer stays below the builder, which needs torch)."""
    recipe = name.split("-", 1)[1].rsplit("-", 1)[0]
    out = dataset_dir() / f"{name}.hdf5"
    print(
        f"[data] {out} is missing: building it now with make_dataset.py "
        f"(about {LOCAL_BUILD_SECONDS[recipe]} s on one core; "
        f"`python make_dataset.py --env {name}` does the same)",
        flush=True,
    )
    done = subprocess.run(build_command(name, out), stderr=subprocess.PIPE, text=True)
    if done.returncode == 0:
        sys.stderr.write(done.stderr)  # its warnings, if any
        return out
    reason = (done.stderr.strip().splitlines() or [f"exit code {done.returncode}"])[-1]
    raise FileNotFoundError(
        f"{out} is missing and cannot be built here: "
        f"{reason.removeprefix('make_dataset.py: error: ')} (or pass --dataset PATH)"
    )


_REQUIRED = ("observations", "actions", "rewards", "terminals")


def _read_hdf5(file: Path, info: DatasetInfo) -> dict[str, np.ndarray]:
    """The D4RL arrays of `file` that the q-learning conversion needs, checked against `info`."""
    import h5py

    need = _REQUIRED + (("infos/goal",) if info.domain == "antmaze" else ())
    try:
        with h5py.File(file, "r") as f:
            keys = []
            f.visit(lambda k: keys.append(k) if isinstance(f[k], h5py.Dataset) else None)
            missing = [k for k in need if k not in keys]
            if missing:
                raise ValueError(
                    f"{file}: missing D4RL keys {missing} (needs {list(need)}, has {sorted(keys)})"
                )
            raw = {k: np.asarray(f[k][()]) for k in (*need, "timeouts") if k in keys}
    except OSError as e:
        raise ValueError(
            f"{file} is not a readable HDF5 file ({e}): truncated or corrupt, e.g. an interrupted "
            "download. Delete it and download or build it again."
        ) from e
    for k, v in raw.items():
        if v.dtype.kind not in "biuf":  # bool, int, float
            raise ValueError(f"{file}: {k} must be numbers, got dtype {v.dtype}")
    obs, act = raw["observations"], raw["actions"]
    if obs.ndim != 2 or len(obs) < 2:
        raise ValueError(f"{file}: observations must be (N >= 2, obs_dim), got {obs.shape}")
    n = len(obs)
    if obs.shape[1] != info.obs_dim:
        raise ValueError(
            f"{file}: observations have {obs.shape[1]} dims but {info.name} (env {info.env_name}) "
            f"has {info.obs_dim}: wrong file for this --env?"
        )
    if act.shape != (n, info.act_dim):
        raise ValueError(
            f"{file}: actions must be ({n}, {info.act_dim}) for {info.name}, got {act.shape}"
        )
    for k in ("rewards", "terminals", "timeouts"):
        if k in raw:
            raw[k] = raw[k].reshape(-1) if raw[k].size == n else raw[k]
            if raw[k].shape != (n,):
                raise ValueError(f"{file}: {k} must have shape ({n},), got {raw[k].shape}")
    if "infos/goal" in raw and raw["infos/goal"].shape != (n, 2):
        raise ValueError(f"{file}: infos/goal must be ({n}, 2), got {raw['infos/goal'].shape}")
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        bad = int((~np.isfinite(raw[k])).sum()) if k in raw else 0
        if bad:  # a NaN flag would read as True
            raise ValueError(f"{file}: {k} has {bad} NaN/inf entries")
    for k in ("terminals", "timeouts"):  # flags: bool, or numbers exactly 0 or 1 (-3 is no flag)
        bad = int((~np.isin(raw[k], (0, 1))).sum()) if k in raw else 0
        if bad:
            shown = np.unique(raw[k][~np.isin(raw[k], (0, 1))])[:3].tolist()
            raise ValueError(f"{file}: {k} must be 0 or 1, got {bad} other entries (e.g. {shown})")
    return raw


def _horizon_finals(terminals: np.ndarray, horizon: int) -> np.ndarray:
    """Files without `timeouts`: d4rl's step counter, a final step where it reaches horizon - 1.

    d4rl resets the counter to 0 at a final step (skipped) and at a terminal, but then counts the
    terminal's own row, so an episode after a terminal starts at 1 (a d4rl quirk, kept).
    """
    n = len(terminals)
    final, term_idx = np.zeros(n - 1, dtype=bool), np.flatnonzero(terminals[:-1])
    s, c = 0, 0  # first row of the episode and the counter there
    while s < n - 1:  # one iteration per episode
        f = s + horizon - 1 - c  # the row where the counter reaches horizon - 1
        k = np.searchsorted(term_idx, s)
        if k < len(term_idx) and term_idx[k] < f:
            s, c = term_idx[k] + 1, 1  # a real terminal ends the episode first (and is kept)
            continue
        if f < n - 1:
            final[f] = True
        s, c = f + 1, 0
    return final


def qlearning_dataset(raw: dict, domain: str, horizon: int = 1000) -> dict[str, np.ndarray]:
    """D4RL `qlearning_dataset(terminate_on_end=False)` as OTR used it, vectorised, plus
    "next_actions" (ReBRAC) and "traj_bounds" (IQL/OTR's trajectory split).

    As OTR's code (otr/dataset_utils.py), the paper's IQL data path: for each row i < N-1 (the
    last sample is always dropped), skip it if it is a final step (`timeouts[i]`; AntMaze:
    infos/goal[i] != infos/goal[i+1], the timeout fix), else keep (s_i, a_i, r_i, s_{i+1},
    a_{i+1}, terminals[i]), where s_{i+1} = observations[i+1] as d4rl builds it (the file's
    next_observations is ignored). A trajectory ends after kept row k when
    |s_{k+1} - next_s_k| > 1e-6 or terminals[k] (and at the end).
    """
    obs, act = raw["observations"], raw["actions"]
    rew, term = raw["rewards"], raw["terminals"].astype(bool)
    if domain == "antmaze" and "infos/goal" in raw:
        goal = raw["infos/goal"]
        final = (goal[:-1] != goal[1:]).any(axis=1)
    elif "timeouts" in raw:
        final = raw["timeouts"][:-1].astype(bool)
    else:
        final = _horizon_finals(term, horizon)
    i = np.flatnonzero(~final)  # kept rows, all < N - 1
    if len(i) == 0:
        raise ValueError("no transitions left after dropping timeouts and the last sample")
    out = {
        "observations": obs[i].astype(np.float32),
        "actions": act[i].astype(np.float32),
        "next_observations": obs[i + 1].astype(np.float32),
        "next_actions": act[i + 1].astype(np.float32),
        "rewards": rew[i].astype(np.float32),
        "terminals": term[i].astype(np.float32),
    }
    gap = np.linalg.norm(out["observations"][1:] - out["next_observations"][:-1], axis=1)
    done = np.append((gap > 1e-6) | (out["terminals"][:-1] == 1.0), True)
    out["traj_bounds"] = np.concatenate([[0], np.flatnonzero(done) + 1]).astype(np.int64)
    return out


def _load_minari(info: DatasetInfo) -> dict[str, np.ndarray]:
    """A Minari dataset from the local store, flattened to D4RL rows, then qlearning_dataset.

    Minari records episodes explicitly, so an episode's last step is a timeout unless it
    terminated (d4rl semantics then drop it); the AntMaze goal-change heuristic is not needed.
    PAPER: AntMaze observations = achieved_goal (xy) ⊕ observation (27), D4RL's 29-dim layout.
    """
    try:
        import minari
    except ImportError as e:
        raise ImportError(f"{info.name} needs minari: pip install 'minari==0.5.4'") from e
    try:
        ds = minari.load_dataset(info.minari_id)
    except FileNotFoundError as e:
        raise FileNotFoundError(
            f"Minari dataset {info.minari_id!r} is not in the local Minari store "
            f"($MINARI_DATASETS_PATH, default ~/.minari/datasets): {e}. Download it where there is "
            f"internet (`pip install 'minari[hf]'; minari download {info.minari_id}`), or build a "
            "local D4RL-format dataset: python make_dataset.py --env hopper-medium-replay-local"
        ) from e
    cols = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    for ep in ds.iterate_episodes():
        o = ep.observations
        if isinstance(o, dict):
            o = np.concatenate([o["achieved_goal"], o["observation"]], axis=1)
        t = len(ep.actions)
        ends = np.zeros(t, dtype=bool)
        ends[-1] = True
        cols["observations"].append(o[:t])
        cols["actions"].append(ep.actions)
        cols["rewards"].append(ep.rewards)
        cols["terminals"].append(np.asarray(ep.terminations, dtype=bool))
        cols["timeouts"].append(ends & ~np.asarray(ep.terminations, dtype=bool))
    raw = {k: np.concatenate(v) for k, v in cols.items()}
    if raw["observations"].shape[1] != info.obs_dim:
        raise ValueError(
            f"{info.minari_id}: observations have {raw['observations'].shape[1]} dims but "
            f"{info.env_name} has {info.obs_dim}"
        )
    return qlearning_dataset(raw, "minari", info.max_episode_steps)


def load_dataset(env: str, path: str | None = None) -> dict[str, np.ndarray]:
    """q-learning dataset of `env` (see qlearning_dataset); `path`: any D4RL-format HDF5 file."""
    info = dataset_info(env)
    if path is None and info.minari_id is not None:
        return _load_minari(info)
    if path is not None and not Path(path).exists():
        raise FileNotFoundError(f"--dataset {path}: no such file")
    if path is not None and Path(path).is_dir():
        raise ValueError(f"--dataset {path} is a folder: give the D4RL-format HDF5 file itself "
                         "(observations, actions, rewards, terminals[, timeouts])")  # fmt: skip
    file = Path(path) if path is not None else _find_file(info)
    if path is None and info.url is None:  # the cached "-local" file: the recipe's, or refused
        check_local_recipe(file, info.name)
    return qlearning_dataset(_read_hdf5(file, info), info.domain, info.max_episode_steps)


def dataset_hash(data: dict[str, np.ndarray]) -> str:
    """sha256 of a q-learning dataset's arrays (what a learner trains on), e.g. to refuse a resume
    on different data that happens to have the same number of transitions."""
    h = hashlib.sha256()
    for k in sorted(data):
        v = np.ascontiguousarray(data[k])
        h.update(f"{k}:{v.dtype.str}:{v.shape}".encode())
        h.update(v.tobytes())
    return h.hexdigest()


def evaluate(env, policy, episodes: int, seed_key: tuple, max_steps: int | None = None) -> list:
    """Returns of `episodes` episodes of `policy` (obs -> action), each episode seeded by
    (*seed_key, episode) only, so that a resumed run sees exactly the same start states.

    PAPER: deterministic actions, 10 episodes (AntMaze 100), D4RL normalized score of the mean.
    max_steps caps an episode (smoke tests only).
    """
    returns = []
    for ep in range(episodes):
        ep_seed = np.random.SeedSequence([*seed_key, ep]).generate_state(1)[0]
        obs, _ = env.reset(seed=int(ep_seed))
        ret, t, done = 0.0, 0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(policy(obs))
            ret, t = ret + float(r), t + 1
            done = terminated or truncated or t == max_steps
        returns.append(ret)
    return returns


# ===== The offline learners' data step: their flags, the labeled buffer, the score =====
@dataclasses.dataclass
class OfflineFlags:
    """The flags iql.py and rebrac.py share: the data and its rewards, the seed, the budget
    (each learner's Args also inherits bookkeeping.RunFlags)."""

    env: str = "hopper-medium-v2"  # dataset id (D4RL, Minari or '<env>-<kind>-local')
    dataset: str | None = None  # HDF5 path (default: the id's file in the D4RL dataset dir)
    reward: Literal[REWARDS] = "oracle"  # the IRL labeler, or oracle: the dataset's own rewards
    n_experts: int = 1  # expert trajectories for the labelers (best-matching one per episode)
    metric: Literal["cosine", "euclidean"] = "cosine"  # state distance used by the labelers
    seed: int = 0  # seeds torch, numpy, python and the batch sampler
    steps: int = 1_000_000  # gradient updates
    eval_every: int | None = None  # updates between evaluations (None: 1e4 / AntMaze 5e4)
    eval_episodes: int | None = None  # episodes per evaluation (None: 10 / AntMaze 100)
    eval_max_steps: int | None = None  # cap on an evaluation episode's length (a quick check)
    deterministic: bool = True  # torch deterministic algorithms on CUDA (CPU kernels already are)


COUNT_FLAGS = ("steps", "eval_every", "eval_episodes", "eval_max_steps", "n_experts")  # >= 1


def saved_rewards(ckpt: dict, data: dict) -> np.ndarray:
    """The rewards a resumed run trained on (its checkpoint's), one per transition of `data` (the
    learner checks the data's content hash against the checkpoint's: Buffer.data_hash)."""
    rewards = ckpt["rewards"].numpy()
    if len(rewards) != len(data["rewards"]):
        raise ValueError(f"{len(rewards)} saved rewards for {len(data['rewards'])} transitions")
    return rewards


@dataclasses.dataclass
class Buffer:
    """An offline dataset as rows [obs, act, reward, mask, next_obs, *extra] of one float32 tensor
    on the device (batches are gathered there), with the state normalization it applied and what
    a checkpoint keeps of it: the rewards, their labeling statistics and the data's hash."""

    rows: torch.Tensor
    obs_mean: torch.Tensor  # zeros / ones without --normalize-states; evaluation uses them too
    obs_std: torch.Tensor
    rewards: torch.Tensor  # (N,) on the CPU
    label_info: dict | None  # otirl_min.relabel's statistics (None on resume: the checkpoint's)
    data_hash: str  # dataset_hash of the transitions, checked on resume


def pack_buffer(data: dict, rewards, label_info, normalize_states: bool, device: str,
                extra: tuple = ()) -> Buffer:  # fmt: skip
    """The rows of `data` with `rewards`; mask = 1 − terminal (PAPER: bootstrap through timeouts,
    not terminals); with normalize_states obs ← (obs − mean) / (std + 1e-3) (CORL)."""
    obs, next_obs = data["observations"], data["next_observations"]
    mean, std = np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32)
    if normalize_states:
        mean, std = obs.mean(0), obs.std(0) + 1e-3
    mask = 1.0 - data["terminals"]
    rewards = torch.as_tensor(rewards)
    cols = [(obs - mean) / std, data["actions"], rewards.numpy()[:, None], mask[:, None]]
    rows = np.concatenate([*cols, (next_obs - mean) / std, *extra], 1).astype(np.float32)
    on_device = lambda x: torch.as_tensor(x, device=device)  # noqa: E731
    return Buffer(on_device(rows), on_device(mean), on_device(std), rewards, label_info,
                  dataset_hash(data))  # fmt: skip


def split_batch(batch: torch.Tensor, obs_dim: int, act_dim: int) -> tuple:
    """Buffer rows (..., row) -> obs, act, reward, mask, next_obs, then the extra columns."""
    d, a = obs_dim, act_dim
    obs, act = batch[..., :d], batch[..., d : d + a]
    reward, mask = batch[..., d + a], batch[..., d + a + 1]
    next_obs, extra = batch[..., d + a + 2 : 2 * d + a + 2], batch[..., 2 * d + a + 2 :]
    return (obs, act, reward, mask, next_obs) + ((extra,) if extra.shape[-1] else ())


def evaluate_score(info: DatasetInfo, env, policy, episodes: int, seed_key: tuple,
                   max_steps: int | None = None) -> tuple[float, float]:  # fmt: skip
    """PAPER: the D4RL normalized score of the mean return over `episodes` (evaluate), and that
    mean return."""
    ret = float(np.mean(evaluate(env, policy, episodes, seed_key, max_steps)))
    return normalized_score(info, ret), ret


# ----- Evaluation envs (offline_envs.py builds D4RL's AntMaze and scores Adroit as D4RL did) -----
_ADROIT_TASK = {ENVS[k][1]: k for k in ADROIT_TASKS}  # gymnasium id -> task


def make_env(info: DatasetInfo, seed: int | None = None):
    """The gymnasium evaluation env of a dataset, with observations of the dataset's layout."""
    if info.domain == "antmaze" and info.minari_id is None:
        env = make_d4rl_antmaze(info.maze, info.max_episode_steps)
    elif info.domain == "antmaze":
        env = _flatten_goal_obs(_minari_antmaze_env(info))
    elif info.domain == "adroit":
        import_robotics(info.env_name)
        env = gym.make(info.env_name, max_episode_steps=info.max_episode_steps)
        env = D4RLAdroit(env, _ADROIT_TASK[info.env_name])
    else:
        env = gym.make(info.env_name, max_episode_steps=info.max_episode_steps)
    if env.observation_space.shape != (info.obs_dim,):
        raise ValueError(
            f"{info.env_name} observations have shape {env.observation_space.shape}, but dataset "
            f"{info.name} has {info.obs_dim} dims"
        )
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


# ----- AntMaze for Minari's data: the env it was recorded in -----
def _minari_antmaze_env(info: DatasetInfo):
    """The env a Minari AntMaze dataset was recorded in (its stored env spec: gymnasium-robotics'
    frame and ant), episodic. Without the dataset in the local store, or without a stored spec,
    the stock id of ENVS.

    D4RL: an AntMaze return is 1 on success, 0 else (REF 0..1), so the episode stops at the
    goal (continuing_task=False; gymnasium-robotics' success radius 0.45).
    """
    import_robotics(info.env_name)
    kwargs = dict(continuing_task=False, max_episode_steps=info.max_episode_steps)
    try:
        import minari

        dataset = minari.load_dataset(info.minari_id)
    except (ImportError, FileNotFoundError):
        return gym.make(info.env_name, **kwargs)
    if dataset.env_spec is None:
        return gym.make(info.env_name, **kwargs)
    return dataset.recover_environment(**kwargs)


def _flatten_goal_obs(env):
    """PAPER: AntMaze observations achieved_goal (xy) ⊕ observation (27), D4RL's 29-dim layout."""
    space = env.observation_space
    low = np.concatenate([space["achieved_goal"].low, space["observation"].low])
    high = np.concatenate([space["achieved_goal"].high, space["observation"].high])
    return gym.wrappers.TransformObservation(
        env,
        lambda o: np.concatenate([o["achieved_goal"], o["observation"]]),
        gym.spaces.Box(low, high, dtype=np.float64),
    )
