"""Labeling speed on D4RL-sized synthetic data (a benchmark, not a test).

    python benchmarks/labelers.py                 # 1000 trajectories x T = 1000, T_e = 1000, d = 17
    python benchmarks/labelers.py --ot-trajs 20   # how many trajectories OT/TemporalOT/POT time

Seg-match and Min-Dist label the whole 1M-transition dataset. OT and TemporalOT are timed per
trajectory on `--ot-trajs` of them, next to POT on the same cost matrices with the same budget
(eps = 0.01, 100 iterations): `sinkhorn_log`, the stable solver that returns our plans, and the
plain (non-log) `sinkhorn`, which is faster but underflows for small eps. Plans are compared.
Run it with one thread (OMP_NUM_THREADS=1) on an idle machine for repeatable numbers.
"""

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import ot

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # works uninstalled too
import bookkeeping as bk  # noqa: E402
import otirl_min as om  # noqa: E402


def synthetic_trajectories(n: int, T: int, d: int, seed: int) -> np.ndarray:
    """(n, T, d) smooth random walks around a non-zero mean, like proprioceptive states."""
    rng = np.random.default_rng(seed)
    start = rng.normal(1.0, 0.5, size=(n, 1, d))
    return start + np.cumsum(rng.normal(0.0, 0.05, size=(n, T, d)), axis=1)


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def label_all(labeler, trajs, expert, **kw) -> float:
    t0 = time.perf_counter()
    for states in trajs:
        labeler(states, expert, **kw)
    return time.perf_counter() - t0


def pot_plan(C: np.ndarray, method: str) -> np.ndarray:
    a, b = np.full(C.shape[0], 1.0 / C.shape[0]), np.full(C.shape[1], 1.0 / C.shape[1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 100 iterations never "converge" at eps = 0.01
        return ot.sinkhorn(a, b, C, reg=0.01, method=method, numItermax=100, stopThr=0.0)


def bench_ot(trajs, expert) -> None:
    ours, ours_t, pot_log, pot_plain, diff = [], [], [], [], 0.0
    for states in trajs:
        ours.append(timed(om.ot_reward, states, expert)[1])
        ours_t.append(timed(om.temporal_ot_reward, states, expert)[1])
        C = om.cost_matrix(states, expert)
        P = om.sinkhorn(C, 0.01, 100)
        Q, t = timed(pot_plan, C, "sinkhorn_log")
        pot_log.append(t)
        pot_plain.append(timed(pot_plan, C, "sinkhorn")[1])
        diff = max(diff, np.abs(P - Q).max())
    runs = {"ot": ours, "temporalOT": ours_t, "pot_log": pot_log, "pot_plain": pot_plain}
    ms = {k: 1e3 * float(np.median(v)) for k, v in runs.items()}
    print(f"  OT (ours)            {ms['ot']:8.1f} ms/trajectory")
    print(f"  TemporalOT (ours)    {ms['temporalOT']:8.1f} ms/trajectory")
    print(f"  POT sinkhorn_log     {ms['pot_log']:8.1f} ms/trajectory (|dP| <= {diff:.0e})")
    print(f"  POT sinkhorn (plain) {ms['pot_plain']:8.1f} ms/trajectory (underflows for small eps)")
    speedup_log, speedup_plain = ms["pot_log"] / ms["ot"], ms["pot_plain"] / ms["ot"]
    print(f"  OT speed-up vs POT sinkhorn_log: {speedup_log:.1f}x, vs plain: {speedup_plain:.2f}x")
    total_ot, total_tot = ms["ot"], ms["temporalOT"]  # ms per trajectory = s per 1000
    print(f"  -> 1000 trajectories: OT ~ {total_ot:.0f} s, TemporalOT ~ {total_tot:.0f} s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n-trajs", type=int, default=1000)
    p.add_argument("--T", type=int, default=1000)
    p.add_argument("--d", type=int, default=17)
    p.add_argument("--ot-trajs", type=int, default=10)
    args = p.parse_args()
    print(bk.machine_line())
    trajs = synthetic_trajectories(args.n_trajs, args.T, args.d, seed=0)
    expert = synthetic_trajectories(1, args.T, args.d, seed=1)[0]
    n_trans = args.n_trajs * args.T
    print(f"{args.n_trajs} trajectories x T = {args.T}, T_e = {args.T}, d = {args.d} "
          f"({n_trans:,} transitions)")  # fmt: skip
    runs = [("segMatch", "cosine", {}), ("segMatch", "euclidean", {}), ("minDist", "cosine", {}),
            ("minDist", "cosine", {"method": "kdtree"})]  # fmt: skip
    for name, metric, kw in runs:
        t = label_all(om.LABELERS[name], trajs, expert, metric=metric, **kw)
        how = f"{name} {metric} {kw.get('method', '')}"
        print(f"  {how:<24} {t:6.2f} s for all ({1e6 * t / n_trans:.2f} us/step)")
    bench_ot(trajs[: args.ot_trajs], expert)


if __name__ == "__main__":
    main()
