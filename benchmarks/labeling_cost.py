"""Labeling cost against T and K, beside the paper's Table 1 (a benchmark, not a test; issue 45).

    OMP_NUM_THREADS=1 python benchmarks/labeling_cost.py          # the full grid
    OMP_NUM_THREADS=1 python benchmarks/labeling_cost.py --quick  # T <= 1000, d = 17, K <= 5

Times one trajectory of T states against K expert trajectories of T_e = T states (smooth random
walks, as benchmarks/labelers.py) for each labeler: OT, TemporalOT, Seg-match, Min-Dist (the
blocked brute force of `relabel`) and Min-Dist's kd-tree form (App. C.1). For K > 1 it is what
`relabel` does per trajectory: every expert, then the best (`best_expert_rewards`). Each point
(T, d, K) runs in a fresh process, the labelers interleaved in rounds (their order rotated); the
median of the rounds' CPU seconds is reported and fitted, beside the wall seconds (with one
thread on an idle core they agree; on a loaded one CPU seconds leave out the waits for a core).

Over T in {125, ..., 4000} at d = 17 and 29 (K = 1) the slope of log time against log T is fitted
per labeler and printed beside Table 1's exponent: OT O(dT^2), TemporalOT O((k_c + d)T^2),
Seg-match O(dT), Min-Dist O(T log T + dT) with a kd-tree (its brute force is O(dT^2), App. C.1).
Over K in {1, 5, 10, 20} at T = 1000 the slope in K (1 for all: one labeling per expert). Writes
OUT.csv and OUT.png, a log-log figure (time against T, one line per labeler; against K beside).
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # works uninstalled too
import otirl_min as om  # noqa: E402

HERE = Path(__file__).resolve().parent
# name: (labeler (states, expert) -> r, Table 1's exponent of T for the form timed here)
LABELERS = {
    "OT": (om.ot_reward, 2),
    "TemporalOT": (om.temporal_ot_reward, 2),
    "Seg-match": (om.seg_match_reward, 1),
    "Min-Dist": (om.min_dist_reward, 2),  # brute force: O(d T^2) (App. C.1), relabel's form
    "Min-Dist kd-tree": (lambda s, e: om.min_dist_reward(s, e, method="kdtree"), 1),  # T log T
}
FULL = dict(T=[125, 250, 500, 1000, 2000, 4000], d=[17, 29], K=[1, 5, 10, 20], K_T=1000, rounds=3)
QUICK = dict(T=[125, 250, 500, 1000], d=[17], K=[1, 5], K_T=1000, rounds=3)


def walks(n: int, T: int, d: int, seed: int) -> np.ndarray:
    """(n, T, d) smooth random walks around a non-zero mean (benchmarks/labelers.py's data)."""
    rng = np.random.default_rng(seed)
    return rng.normal(1.0, 0.5, size=(n, 1, d)) + np.cumsum(rng.normal(0, 0.05, (n, T, d)), 1)


def time_point(T: int, d: int, K: int, rounds: int, names=tuple(LABELERS)) -> dict:
    """{labeler: [(CPU seconds, wall seconds) of each round]} for one trajectory against K
    experts, T = T_e. CPU seconds (time.process_time) are what is fitted: with one thread on an
    idle core they are the wall seconds, on a loaded one they leave out the waits for a core."""
    states, experts = walks(1, T, d, seed=0)[0], list(walks(K, T, d, seed=1))
    for name in names:  # warm-up (imports, first allocations), on a small problem
        LABELERS[name][0](states[:50], experts[0][:50])
    times = {name: [] for name in names}
    for r in range(rounds):
        for name in np.roll(names, -r):  # a different labeler first in each round
            labeler = LABELERS[name][0]
            t0, c0 = time.perf_counter(), time.process_time()
            om.best_expert_rewards(states, experts, labeler, lambda raw: raw)
            times[name].append((time.process_time() - c0, time.perf_counter() - t0))
    return times


def grid(cfg: dict) -> list[tuple[int, int, int]]:
    """The (T, d, K) points: the T sweep at K = 1 for each d, then the K sweep at T = K_T."""
    points = [(T, d, 1) for d in cfg["d"] for T in cfg["T"]]
    points += [(cfg["K_T"], cfg["d"][0], K) for K in cfg["K"] if K > 1]
    return points


def run(cfg: dict, names=tuple(LABELERS)) -> list[dict]:
    """One row per (labeler, T, d, K): the median CPU and wall seconds and every round's CPU
    seconds; each point in a fresh process (spawned one after the other, never two at once)."""
    rows, spawn = [], multiprocessing.get_context("spawn")
    for T, d, K in grid(cfg):
        with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
            times = pool.submit(time_point, T, d, K, cfg["rounds"], names).result()
        for name, ts in times.items():
            cpu, wall = np.array(ts).T
            rows.append(dict(labeler=name, T=T, d=d, K=K, median_s=float(np.median(cpu)),
                             median_wall_s=float(np.median(wall)),
                             rounds_cpu_s=" ".join(f"{t:.5f}" for t in cpu)))  # fmt: skip
            print(f"  T = {T:5d}, d = {d}, K = {K:2d}  {name:<17} {rows[-1]['median_s']:9.4f} s "
                  f"CPU ({rows[-1]['median_wall_s']:.4f} s wall)", flush=True)  # fmt: skip
    return rows


def fit_slope(x, y) -> float:
    """The least-squares slope of log y against log x: the exponent p of y ~ c x^p."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 2 or (x <= 0).any() or (y <= 0).any():
        raise ValueError("a slope needs at least two points with positive x and y")
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def slopes(rows: list[dict], over: str = "T") -> dict:
    """{(labeler, d): fitted exponent} over T at K = 1 (over="T"), or {(labeler, T, d):
    exponent} over K (over="K"), from the rows of `run` (or a CSV read back)."""
    fixed = ("d",) if over == "T" else ("T", "d")
    groups: dict = {}
    for row in rows:
        if over == "T" and int(row["K"]) != 1:
            continue
        groups.setdefault((row["labeler"], *(int(row[k]) for k in fixed)), []).append(row)
    fits = {}
    for key, group in groups.items():
        if len({int(r[over]) for r in group}) >= 2:
            xs = [int(r[over]) for r in group]
            fits[key] = fit_slope(xs, [float(r["median_s"]) for r in group])
    return fits


def write_csv(rows: list[dict], path: Path, header: list[str]) -> None:
    with open(path, "w", newline="") as f:
        for line in header:
            f.write(f"# {line}\n")
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def read_csv(path: Path) -> tuple[list[dict], list[str]]:
    lines = Path(path).read_text().splitlines()
    header = [line[2:] for line in lines if line.startswith("# ")]
    return list(csv.DictReader(line for line in lines if not line.startswith("#"))), header


def series(rows: list[dict], name: str, x: str, **fixed) -> list[tuple[int, float]]:
    """(x, median seconds) of one labeler's rows with the `fixed` values (e.g. d=17, K=1)."""
    keep = [
        r for r in rows if r["labeler"] == name and all(int(r[k]) == v for k, v in fixed.items())
    ]
    return sorted((int(r[x]), float(r["median_s"])) for r in keep)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_T, by_K = slopes(rows, "T"), slopes(rows, "K")
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4))
    colors = dict(zip(LABELERS, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    first_d = min(d for _, d in by_T)
    for (name, d), slope in sorted(by_T.items()):
        label = f"{name}, d = {d}: slope {slope:.2f} (Table 1: {LABELERS[name][1]})"
        pts = series(rows, name, "T", d=d, K=1)
        style = "-o" if d == first_d else "--s"
        axes[0].plot(*zip(*pts, strict=True), style, color=colors[name], ms=4, label=label)
    axes[0].set(
        xlabel="T = T_e (states per trajectory)", ylabel="CPU seconds per trajectory, K = 1"
    )
    axes[0].set_title("time against T (solid: first d, dashed: second)")
    for (name, T, d), slope in sorted(by_K.items()):
        pts = series(rows, name, "K", T=T, d=d)
        axes[1].plot(*zip(*pts, strict=True), "-o", color=colors[name], ms=4,
                     label=f"{name}, T = {T}, d = {d}: slope {slope:.2f} (expected 1)")  # fmt: skip
    axes[1].set(xlabel="K (expert trajectories)", ylabel="CPU seconds per trajectory")
    axes[1].set_title("time against K")
    for ax in axes:
        ax.set(xscale="log", yscale="log")
        if ax.lines:
            ax.legend(fontsize=7.5)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(rows: list[dict]) -> list[str]:
    """The fitted slopes beside Table 1's exponents, as Markdown table rows."""
    lines = ["| labeler | d | fitted slope in T | Table 1 |", "|---|---|---|---|"]
    for (name, d), s in sorted(slopes(rows, "T").items()):
        lines.append(f"| {name} | {d} | {s:.2f} | {LABELERS[name][1]} |")
    by_K = slopes(rows, "K")
    if by_K:
        lines += ["", "| labeler | T | d | fitted slope in K | expected |", "|---|---|---|---|---|"]
        lines += [f"| {n} | {T} | {d} | {s:.2f} | 1 |" for (n, T, d), s in sorted(by_K.items())]
    return lines


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="T <= 1000, d = 17, K in {1, 5}")
    p.add_argument("--T", type=int, nargs="+", help="T = T_e values (default: the full grid's)")
    p.add_argument("--d", type=int, nargs="+")
    p.add_argument("--K", type=int, nargs="+")
    p.add_argument("--rounds", type=int)
    p.add_argument("--labelers", nargs="+", default=list(LABELERS), choices=list(LABELERS))
    p.add_argument("--note", default="", help="said in the CSV and the figure, e.g. the load")
    p.add_argument("--out", type=Path, default=HERE / "labeling_cost",
                   help="writes OUT.csv and OUT.png")  # fmt: skip
    p.add_argument("--replot", action="store_true", help="the figure and slopes from OUT.csv")
    args = p.parse_args(argv)
    if args.replot:
        rows, header = read_csv(args.out.with_suffix(".csv"))
    else:
        cfg = dict(QUICK if args.quick else FULL)
        for key in ("T", "d", "K", "rounds"):
            cfg[key] = getattr(args, key) or cfg[key]
        import bookkeeping  # torch: in this process only, not in each point's

        machine = bookkeeping.machine_line()
        print(machine)
        t0 = time.perf_counter()
        rows = run(cfg, tuple(args.labelers))
        header = [machine, f"grid {cfg}; {time.perf_counter() - t0:.0f} s; {args.note}"]
        write_csv(rows, args.out.with_suffix(".csv"), header)
    plot(rows, args.out.with_suffix(".png"), "\n".join(header))
    print("\n".join(report(rows)))
    return rows


if __name__ == "__main__":
    main()
