"""App. C.1 at its own scale: relabel an antmaze-large-play-sized dataset with K = 20 experts
(a benchmark, not a test; issue 45).

    OMP_NUM_THREADS=1 python benchmarks/relabel_at_scale.py --workers 2       # the full table
    OMP_NUM_THREADS=1 python benchmarks/relabel_at_scale.py --episodes 25 --T 100   # a check
    OMP_NUM_THREADS=1 python benchmarks/relabel_at_scale.py --levers --episodes 4 --n-experts 5

The data are synthetic (no AntMaze file is in reach here): a D4RL-format HDF5 of `--episodes`
episodes of `--T` steps (1000 x 1000 by default, as antmaze-large-play-v2: ~1M transitions),
29-dim observations (xy first, then 27 smooth joint coordinates), 8-dim actions, the sparse
reward 1 within 0.5 of the evaluation goal (a tenth of the episodes start at D4RL's start cell,
the origin, and walk there), and D4RL's broken AntMaze timeouts (all False; the goal changes at
each episode end). It is read back by offline_data.load_dataset("antmaze-large-play-v2"), which
does the AntMaze post-processing (episodes split where the goal changes, that transition
dropped), then relabeled end to end by otirl_min.relabel(domain="antmaze"): the start-cell
expert rule, 5 exp(T r) squashing (beta 1, OTR's AntMaze config), scale 1000 / return spread,
bias -2. Each labeler is timed (wall and CPU, workers included) beside App. C.1's GPU figures.

--levers: per trajectory against K experts, OT's Sinkhorn as relabel runs it, against (a) the
exp restart at every absorption (`_FOLD_BOUND = 0`, the plain form of the fold) and (b) the K
plans of a trajectory as one batched Sinkhorn ((K, T, T_e) costs); CPU seconds, interleaved in
rounds, the labels compared.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import offline_data  # noqa: E402
import otirl_min as om  # noqa: E402

ENV = "antmaze-large-play-v2"
GOAL = np.array([32.0, 24.0])  # about D4RL's large-maze evaluation goal, in D4RL's frame
# PAPER: App. C.1, antmaze-large-play, K = 20, JAX on a GPU.
PAPER_MINUTES = {"ot": 48.0, "temporalOT": 58.0, "iql_1M_steps": 20.0}
NAMES = {"ot": "OT", "temporalOT": "TemporalOT", "segMatch": "Seg-match", "minDist": "Min-Dist"}


def write_antmaze_file(path: Path, episodes: int = 1000, T: int = 1000, seed: int = 0) -> None:
    """A D4RL-format AntMaze HDF5 (see the module docstring); vectorised, ~1 GB for 1M rows."""
    rng = np.random.default_rng(seed)
    n = episodes * T
    start = rng.uniform([0, 0], [36, 24], size=(episodes, 2))
    goal = rng.uniform([0, 0], [36, 24], size=(episodes, 2))
    to_goal = np.arange(episodes) % 10 == 0  # a tenth: from the start cell to the eval goal
    start[to_goal] = rng.normal(0, 0.3, size=(to_goal.sum(), 2))
    goal[to_goal] = GOAL
    progress = np.minimum(1.0, np.linspace(0, 1.25, T))[None, :, None]  # arrive, then stay
    noise = np.cumsum(rng.normal(0, 0.05, (episodes, T, 2)), axis=1)
    xy = start[:, None] + (goal - start)[:, None] * progress + noise
    steps = rng.normal(0, 0.05, (episodes, T, 27))
    joints = rng.normal(0, 0.5, (episodes, 1, 27)) + np.cumsum(steps, axis=1)
    obs = np.concatenate([xy, joints], axis=2).reshape(n, 29).astype(np.float32)
    rewards = (np.linalg.norm(obs[:, :2] - GOAL, axis=1) < 0.5).astype(np.float32)
    goals = np.repeat(goal, T, axis=0).astype(np.float32)
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["next_observations"] = np.concatenate([obs[1:], obs[-1:]])
        f["actions"] = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
        f["rewards"] = rewards
        f["terminals"] = np.zeros(n, dtype=bool)
        f["timeouts"] = np.zeros(n, dtype=bool)  # D4RL's AntMaze timeouts are broken
        f["infos/goal"] = goals
        f["infos/qpos"] = obs[:, :15]
        f["infos/qvel"] = obs[:, 15:]


def load(episodes: int, T: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "antmaze-large-play-synthetic.hdf5"
        t0 = time.perf_counter()
        write_antmaze_file(path, episodes, T)
        t1 = time.perf_counter()
        data = offline_data.load_dataset(ENV, str(path))
        t2 = time.perf_counter()
    b = data["traj_bounds"]
    print(f"data: synthetic {ENV}-sized, {episodes} episodes x {T} steps written in {t1 - t0:.1f}"
          f" s, loaded (AntMaze goal-change split) in {t2 - t1:.1f} s: {len(data['rewards']):,} "
          f"transitions, {len(b) - 1} trajectories of {np.diff(b).min()}-{np.diff(b).max()} steps, "
          f"obs {data['observations'].shape[1]}")  # fmt: skip
    return data


def cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (relabel's workers)."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def relabel_table(data: dict, rewards, n_experts: int, workers: int, tol) -> list[dict]:
    start_xy = offline_data.dataset_info(ENV).start_xy
    rows = []
    for reward in rewards:
        t0, c0 = time.perf_counter(), cpu_seconds()
        _, stats = om.relabel(data, reward, "antmaze", n_experts, start_xy=start_xy,
                              verbose=False, workers=workers, sinkhorn_tol=tol)  # fmt: skip
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        rows.append(dict(reward=reward, wall=wall, cpu=cpu, its=stats["sinkhorn_iterations"],
                         spearman=stats["spearman"]))  # fmt: skip
        print(f"  {NAMES[reward]:<11} {wall:8.1f} s wall ({wall / 60:5.1f} min), {cpu:8.1f} s CPU,"
              f" Sinkhorn iterations {stats['sinkhorn_iterations']}, Spearman rho "
              f"{stats['spearman']:.3f}", flush=True)  # fmt: skip
    return rows


def print_markdown(rows: list[dict], n: int, workers: int) -> None:
    here = f"relabel here ({workers} process(es), {n:,} transitions)"
    print(f"\n| labeler | {here} | paper (JAX, GPU) |")
    print("|---|---|---|")
    for row in rows:
        paper = PAPER_MINUTES.get(row["reward"])
        paper = f"{paper:.0f} min" if paper else "(not given)"
        minutes = f"{row['wall'] / 60:.1f} min ({row['cpu'] / 60:.1f} CPU-min)"
        print(f"| {NAMES[row['reward']]} | {minutes} | {paper} |")
    print(f"| IQL, 1M updates | docs/iql.md | {PAPER_MINUTES['iql_1M_steps']:.0f} min |")


def levers(data: dict, n_experts: int, rounds: int) -> None:
    """OT per trajectory against K experts: relabel's form, the exp restart, one batched plan."""
    b, obs = data["traj_bounds"], data["observations"]
    experts = [obs[b[k] : b[k + 1]] for k in om.select_experts(data, "antmaze", n_experts)]
    trajs = [obs[b[k] : b[k + 1]] for k in range(len(b) - 1)]

    def looped():
        return [np.stack([om.ot_reward(s, e) for e in experts]) for s in trajs]

    def exp_restart():
        saved, om._FOLD_BOUND = om._FOLD_BOUND, 0.0
        try:
            return looped()
        finally:
            om._FOLD_BOUND = saved

    def batched():  # needs experts of one length; (K, T, T_e) costs, one Sinkhorn
        out = []
        for s in trajs:
            C = np.stack([om.cost_matrix(s, e) for e in experts])
            out.append(-(om.sinkhorn(C) * C).sum(-1))
        return out

    forms = {"relabel's (fold)": looped, "exp restart": exp_restart}
    if len({len(e) for e in experts}) == 1:
        forms["batched K"] = batched
    times, labels = {k: [] for k in forms}, {}
    for r in range(rounds):
        for name in np.roll(list(forms), -r):
            c0 = time.process_time()
            labels[name] = forms[name]()
            times[name].append(time.process_time() - c0)
    ref = labels["relabel's (fold)"]
    print(f"levers: OT, {len(trajs)} trajectories x K = {n_experts} experts, {rounds} rounds "
          "(median CPU s per trajectory, largest relative label difference)")  # fmt: skip
    base = np.median(times["relabel's (fold)"])
    for name, ts in times.items():
        pairs = zip(labels[name], ref, strict=True)
        diff = max(float(np.max(np.abs(x - y) / np.abs(y))) for x, y in pairs)
        t = np.median(ts) / len(trajs)
        ratio = np.median(ts) / base
        print(f"  {name:<17} {t:8.3f} s ({ratio:.2f}x relabel's), |dr|/|r| <= {diff:.1e}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--T", type=int, default=1000)
    p.add_argument("--n-experts", type=int, default=20)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--sinkhorn-tol", type=float, default=None, help="opt-in; default 100 its")
    p.add_argument("--rewards", nargs="+", default=list(NAMES), choices=list(NAMES))
    p.add_argument("--levers", action="store_true")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    import bookkeeping

    print(bookkeeping.machine_line())
    data = load(args.episodes, args.T)
    if args.levers:
        return levers(data, args.n_experts, args.rounds)
    print(f"relabel, K = {args.n_experts}, cosine, domain antmaze, workers {args.workers}, "
          f"Sinkhorn tol {args.sinkhorn_tol}")  # fmt: skip
    rows = relabel_table(data, args.rewards, args.n_experts, args.workers, args.sinkhorn_tol)
    print_markdown(rows, len(data["rewards"]), args.workers)


if __name__ == "__main__":
    main()
