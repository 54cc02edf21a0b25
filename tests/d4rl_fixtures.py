"""Tiny D4RL-format HDF5 files for tests, with the expected q-learning dataset.

`write_tiny_d4rl` writes the D4RL layout (observations, actions, rewards, terminals, timeouts,
next_observations, infos/qpos, infos/qvel; AntMaze adds infos/goal) with realistic flags, and
returns what D4RL's `qlearning_dataset` (terminate_on_end=False) + IQL/OTR's trajectory split
give on it, computed here with a plain per-row loop that follows the reference code step by
step (the loader under test is vectorised, so the two are independent).

Default layout (horizon 5): episode 0 times out at the horizon, episode 1 terminates after 3
steps, episode 2 times out, episode 3 is a short last episode cut by the end of the file (no
flag). Each episode's first observation is a fresh reset, so the file's `next_observations` of a
final step differs from the next row's observation, as in real D4RL files.

AntMaze mode (`antmaze=True`) mimics the case the AntMaze timeout fix exists for: the ant is
not reset between episodes (observations are continuous across the boundary), the goal
`infos/goal` is resampled at each episode end, and `timeouts` is all False (as in the broken
antmaze timeouts). Only the goal change reveals the episode ends; transitions where the goal
changes are skipped and `terminals` stay the real ones (a terminal episode reaches its goal one
step before the goal changes, so its terminal transition is kept).
"""

from __future__ import annotations

import h5py
import numpy as np


def reference_qlearning(data: dict, antmaze: bool = False, horizon: int = 1000) -> dict:
    """D4RL `qlearning_dataset` (terminate_on_end=False) / IQL's AntMaze variant, row by row.

    Without a "timeouts" key, d4rl counts steps: a final step when episode_step == horizon - 1.
    """
    obs, act, rew, term = data["observations"], data["actions"], data["rewards"], data["terminals"]
    n = len(rew)
    out = {k: [] for k in ("observations", "actions", "next_observations", "next_actions")}
    out["rewards"], out["terminals"] = [], []
    episode_step = 0
    for i in range(n - 1):  # the last sample is always dropped
        if antmaze:
            final_timestep = bool((data["infos/goal"][i] != data["infos/goal"][i + 1]).any())
        elif "timeouts" in data:
            final_timestep = bool(data["timeouts"][i])
        else:
            final_timestep = episode_step == horizon - 1
        if final_timestep:  # skip, and do not mark the timeout as terminal
            episode_step = 0
            continue
        if term[i]:
            episode_step = 0
        out["observations"].append(obs[i])
        out["actions"].append(act[i])
        out["next_observations"].append(obs[i + 1])  # D4RL ignores the file's next_observations
        out["next_actions"].append(act[i + 1])
        out["rewards"].append(rew[i])
        out["terminals"].append(float(term[i]))
        episode_step += (
            1  # as d4rl: also right after a reset at a terminal (the count restarts at 1)
        )
    q = {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}
    # IQL/OTR split: a trajectory ends after i if obs[i+1] != next_obs[i] or terminals[i].
    m = len(q["rewards"])
    bounds = [0]
    for i in range(m):
        last = i == m - 1
        if (
            last
            or np.linalg.norm(q["observations"][i + 1] - q["next_observations"][i]) > 1e-6
            or q["terminals"][i] == 1.0
        ):
            bounds.append(i + 1)
    q["traj_bounds"] = np.asarray(bounds, dtype=np.int64)
    return q


def write_tiny_d4rl(
    path,
    obs_dim: int = 11,
    act_dim: int = 3,
    episode_lengths: tuple[int, ...] = (5, 3, 5, 2),
    terminal_last: tuple[bool, ...] = (False, True, False, False),
    seed: int = 0,
    antmaze: bool = False,
) -> dict:
    """Write a tiny D4RL-format HDF5 at `path`; return the expected q-learning dataset.

    Episode k has `episode_lengths[k]` rows. If `terminal_last[k]` its last row (AntMaze: the
    row before it) is a real terminal; otherwise every episode but the last gets `timeouts=True`
    on its last row (the horizon), and the last episode is cut by the end of the file (no flag).
    In AntMaze mode obs_dim is forced to 29 (xy first), `timeouts` is all False and `infos/goal`
    changes at each episode end (see the module docstring).

    Returns a dict with:
      n_transitions: int, the exact q-learning transition count;
      traj_bounds: (n_traj+1,) int64 offsets, as OTR/IQL split trajectories;
      observations, actions, next_observations, next_actions, rewards, terminals: the expected
        arrays (float32); traj_returns: true return of each trajectory;
      raw: the arrays written to the file; episode_lengths, terminal_last: as given.
    """
    if len(episode_lengths) != len(terminal_last):
        raise ValueError("episode_lengths and terminal_last must have the same length")
    if antmaze:
        obs_dim, act_dim = 29, 8
    rng = np.random.default_rng(seed)
    n_ep = len(episode_lengths)
    obs, nxt, act, rew, term, tout, goal = [], [], [], [], [], [], []
    state = rng.normal(size=obs_dim).astype(np.float32)
    for k, (length, is_term) in enumerate(zip(episode_lengths, terminal_last, strict=True)):
        if not antmaze:  # a fresh reset for each episode
            state = rng.normal(size=obs_dim).astype(np.float32)
        else:  # the ant keeps walking; start each episode at a different distance from (0, 0)
            state[:2] = np.array([0.5 * k, 0.25 * k], dtype=np.float32) + state[:2] * 0.01
        g = rng.uniform(-10, 10, size=2).astype(np.float32)
        for t in range(length):
            step = 0.1 * rng.normal(size=obs_dim).astype(np.float32)
            obs.append(state.copy())
            state = state + step
            nxt.append(state.copy())
            act.append(rng.uniform(-1, 1, size=act_dim).astype(np.float32))
            rew.append(np.float32(rng.uniform(0, 1) + k))  # returns grow with k: distinct ranks
            last = t == length - 1
            # AntMaze: the goal is reached one step before the episode (goal) ends.
            term_row = length - 2 if antmaze and length >= 2 else length - 1
            term.append(bool(is_term and t == term_row))
            tout.append(bool(last and not is_term and k < n_ep - 1 and not antmaze))
            goal.append(g)
    n = len(rew)
    raw = {
        "observations": np.asarray(obs, dtype=np.float32),
        "next_observations": np.asarray(nxt, dtype=np.float32),
        "actions": np.asarray(act, dtype=np.float32),
        "rewards": np.asarray(rew, dtype=np.float32),
        "terminals": np.asarray(term, dtype=bool),
        "timeouts": np.asarray(tout, dtype=bool),
    }
    if antmaze:
        raw["infos/goal"] = np.asarray(goal, dtype=np.float32)
        raw["infos/qpos"] = raw["observations"][:, :15].copy()
        raw["infos/qvel"] = raw["observations"][:, 15:].copy()
    else:
        nq = obs_dim // 2 + 1
        raw["infos/qpos"] = rng.normal(size=(n, nq)).astype(np.float32)
        raw["infos/qvel"] = rng.normal(size=(n, obs_dim - nq + 1)).astype(np.float32)
    with h5py.File(path, "w") as f:
        for key, value in raw.items():
            f.create_dataset(key, data=value)
        f.create_group("metadata").attrs["source"] = "tests/d4rl_fixtures.py"

    q = reference_qlearning(raw, antmaze)
    b = q["traj_bounds"]
    q["traj_returns"] = np.array(
        [q["rewards"][b[i] : b[i + 1]].sum() for i in range(len(b) - 1)], dtype=np.float64
    )
    q["n_transitions"] = len(q["rewards"])
    q["raw"] = raw
    q["episode_lengths"] = tuple(episode_lengths)
    q["terminal_last"] = tuple(terminal_last)
    return q
