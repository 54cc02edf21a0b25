"""Benchmark (not a test): otirl_min.relabel() on a D4RL-sized synthetic dataset.

1000 trajectories x 1000 steps, 17-dim observations (a HalfCheetah/Walker2d-sized dataset, 1M
transitions), labeled against the best trajectory with each reward. OT and TemporalOT solve one
1000 x 1000 Sinkhorn per trajectory, so by default they run on the first --ot-trajectories
trajectories and the full-dataset time is extrapolated (marked "~"). With --load, a 1M-row
D4RL-format HDF5 file is also written to a temporary folder and load_dataset() is timed.

    OMP_NUM_THREADS=1 python benchmarks/relabel.py [--ot-trajectories 1000] [--load]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bookkeeping as bk  # noqa: E402
import offline_data  # noqa: E402
import otirl_min as om  # noqa: E402


def synthetic_dataset(n_traj=1000, T=1000, d=17, seed=0) -> dict:
    """Smooth random-walk trajectories; true reward = forward progress of coordinate 0."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 1.0, size=(n_traj, 1, 1))  # trajectory quality
    steps = 0.1 * rng.normal(size=(n_traj, T, d))
    steps[..., 0] += speed[..., 0] * 0.2
    obs = (np.cumsum(steps, axis=1) + rng.normal(size=(n_traj, 1, d))).reshape(-1, d)
    rewards = np.repeat(speed.reshape(-1), T) + 0.05 * rng.normal(size=n_traj * T)
    return {
        "observations": obs.astype(np.float32),
        "rewards": rewards.astype(np.float32),
        "traj_bounds": np.arange(0, n_traj * T + 1, T, dtype=np.int64),
    }


def subset(dataset: dict, n_traj: int) -> dict:
    end = dataset["traj_bounds"][n_traj]
    return {
        "observations": dataset["observations"][:end],
        "rewards": dataset["rewards"][:end],
        "traj_bounds": dataset["traj_bounds"][: n_traj + 1],
    }


def time_load(n_rows=1_000_000, d=17) -> float:
    import h5py

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "big.hdf5")
        obs = rng.normal(size=(n_rows, d)).astype(np.float32)
        timeouts = np.zeros(n_rows, dtype=bool)
        timeouts[999::1000] = True
        with h5py.File(path, "w") as f:
            f["observations"] = obs
            f["next_observations"] = np.roll(obs, -1, axis=0)
            f["actions"] = rng.uniform(-1, 1, size=(n_rows, 6)).astype(np.float32)
            f["rewards"] = rng.normal(size=n_rows).astype(np.float32)
            f["terminals"] = np.zeros(n_rows, dtype=bool)
            f["timeouts"] = timeouts
        t0 = time.perf_counter()
        data = offline_data.load_dataset("halfcheetah-medium-v2", path=path)
        seconds = time.perf_counter() - t0
    print(
        f"load_dataset: {n_rows} rows -> {len(data['rewards'])} transitions, "
        f"{len(data['traj_bounds']) - 1} trajectories in {seconds:.2f} s"
    )
    return seconds


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ot-trajectories", type=int, default=50)
    p.add_argument("--rewards", nargs="+", default=["segMatch", "minDist", "temporalOT", "ot"])
    p.add_argument("--load", action="store_true")
    args = p.parse_args()
    print(bk.machine_line())
    if args.load:
        time_load()
    data = synthetic_dataset()
    n_traj = len(data["traj_bounds"]) - 1
    print(f"relabel: {n_traj} trajectories x 1000 steps, obs 17, K = 1, cosine")
    for reward in args.rewards:
        k = min(args.ot_trajectories, n_traj) if reward in ("ot", "temporalOT") else n_traj
        _, stats = om.relabel(subset(data, k), reward, "mujoco", verbose=False)
        s = stats["labeling_seconds"]
        full = f"{s:.2f} s" if k == n_traj else f"~{s * n_traj / k:.0f} s (from {k} trajectories)"
        print(
            f"  {reward:>10}: {full} for the dataset, {1e3 * s / k:.1f} ms/trajectory, "
            f"Spearman rho {stats['spearman']:.3f}"
        )


if __name__ == "__main__":
    main()
