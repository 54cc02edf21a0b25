"""Turn every summary.json under a results folder into the paper's tables and figures.

    python results.py --out results   # writes results/tables/*.md|csv and results/figures/*.png

Tables follow the paper's layout: one per learner (IQL Table 2, ReBRAC Tables 5-7, TD3+BC Table 8,
DrQ-v2 Table 12), rows datasets or tasks in the paper's order, columns methods, cells "mean ± std
(seeds)" over seeds of avg4 (the mean of the last four evaluations), then the paper's number for the
same cell (`paper/scores.csv`, which names the table and row of each number), domain totals, and
the paper's highlighting: a score in bold when it is >= 95% of its row's best IRL score (oracle
and BC are not highlighted). Figures: per-domain aggregate bars (Figure 1-2), learning curves with
seed bands (Figures 2-3), and score against the number of experts K (Figure 4).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
PAPER = ROOT / "paper" / "scores.csv"
METHODS = ("oracle", "ot", "temporalOT", "segMatch", "minDist")
IRL = METHODS[1:]
DOMAINS = {"hopper": "MuJoCo", "halfcheetah": "MuJoCo", "walker2d": "MuJoCo", "pen": "Adroit"}
DOMAINS |= {"door": "Adroit", "hammer": "Adroit", "relocate": "Adroit", "antmaze": "Antmaze"}
# MetaWorld task -> the paper's row name (Table 12 writes the v2 names, basketball v3).
METAWORLD = {t: f"{t}-v2" for t in ("window-open", "door-open", "door-lock", "push", "stick-push")}
METAWORLD |= {t: f"{t}-v2" for t in ("button-press-topdown", "hand-insert", "lever-pull")}
METAWORLD["basketball"] = "basketball-v3"


def paper_row(env: str) -> str:
    """A run's dataset id -> the paper's row name: hopper-medium-replay-v2 / -local / Minari ->
    hopper-medium-replay; antmaze-umaze -> antmaze-umaze-play (the paper's name); MetaWorld
    door-open-v3 -> door-open-v2 (the paper's task names)."""
    if env.count("/") == 2:  # Minari: mujoco/hopper/medium-v0, D4RL/antmaze/umaze-v1
        _, name, kind = env.split("/")
        env = f"{name}-{kind.rsplit('-v', 1)[0]}"
    elif env.endswith("-local"):
        env = env.removesuffix("-local")
    elif env.rsplit("-", 1)[-1] in ("v0", "v1", "v2", "v3"):
        base = env.rsplit("-", 1)[0]
        env = METAWORLD.get(base, base)
    return "antmaze-umaze-play" if env == "antmaze-umaze" else env


def domain(row: str) -> str:
    if row in METAWORLD.values():
        return "Metaworld"
    return DOMAINS.get(row.split("-")[0], "other")


def load_summaries(out: Path) -> list[dict]:
    """Every finished run's summary.json under `out` (unfinished ones are left out)."""
    runs = []
    for path in sorted(out.rglob("summary.json")):
        s = json.loads(path.read_text())
        finished = s.get("steps", 0) >= s.get("total_steps", 1)  # drqv2 ends on an episode
        if finished and s.get("success_rate_avg4", s.get("normalized_score_avg4")) is not None:
            runs.append(s | {"path": str(path.parent)})
    return runs


def score_of(run: dict) -> float:
    return run.get("success_rate_avg4", run["normalized_score_avg4"])


def load_paper(path: Path = PAPER) -> dict:
    """(algo, row, method) -> (mean, std, table) of the paper's numbers (paper/scores.csv)."""
    with open(path) as f:
        return {
            (r["algo"], r["row"], r["method"]): (
                float(r["mean"]),
                float(r["std"] or "nan"),
                r["table"],
            )
            for r in csv.DictReader(f)
        }


def cells(runs: list[dict]) -> dict:
    """(algo, n_experts, row, method) -> avg4 of every seed."""
    out = defaultdict(list)
    for r in runs:
        k = r.get("config", {}).get("n_experts", 1)
        out[(learner(r), k, paper_row(r["env"]), r["reward"])].append(score_of(r))
    return out


def learner(run: dict) -> str:
    """The run's algo, with -euclidean (Table 4) or -bf16 when it was not the default."""
    config = run.get("config", {})
    name = run["algo"] + ("-euclidean" if config.get("metric") == "euclidean" else "")
    return name + ("-bf16" if config.get("precision") == "bf16" else "")


def fmt(values: list[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values):.1f} ({len(values)})"


def table_rows(algo: str, k: int, scores: dict, paper: dict) -> list[dict]:
    """One dict per dataset row: method -> our cell and the paper's."""
    rows = sorted({r for (a, kk, r, _) in scores if a == algo and kk == k}, key=_paper_order(paper))
    out = []
    for row in rows:
        ours = {m: scores.get((algo, k, row, m)) for m in METHODS}
        best = max((np.mean(v) for m, v in ours.items() if m in IRL and v), default=None)
        entry = {"row": row, "domain": domain(row)}
        for m in METHODS:
            v, p = ours[m], paper.get((algo, row, m))
            bold = v is not None and m in IRL and best is not None and np.mean(v) >= 0.95 * best
            cell = "" if v is None else (f"**{fmt(v)}**" if bold else fmt(v))
            entry[m] = cell
            entry[f"{m}_mean"] = float(np.mean(v)) if v else None
            entry[f"{m}_paper"] = "" if p is None else f"{p[0]:.2f}"
        out.append(entry)
    return out


def _paper_order(paper: dict):
    order = {}
    for _, row, _ in paper:
        order.setdefault(row, len(order))
    return lambda row: (order.get(row, len(order)), row)


def totals(rows: list[dict]) -> list[dict]:
    """Per domain: the sum of the mean scores over the rows present (the paper's '-total' rows)."""
    out = []
    for d in dict.fromkeys(r["domain"] for r in rows):
        mine = [r for r in rows if r["domain"] == d]
        entry = {"row": f"{d}-total ({len(mine)} rows)", "domain": d}
        for m in METHODS:
            vals = [r[f"{m}_mean"] for r in mine if r[f"{m}_mean"] is not None]
            entry[m] = f"{sum(vals):.1f}" if vals else ""
            papers = [float(r[f"{m}_paper"]) for r in mine if r[f"{m}_paper"]]
            entry[f"{m}_paper"] = f"{sum(papers):.2f}" if papers else ""
        out.append(entry)
    return out


def markdown(title: str, rows: list[dict]) -> str:
    head = "| dataset | " + " | ".join(f"{m} | paper" for m in METHODS) + " |"
    lines = [f"# {title}", "", head, "|---|" + "---|---|" * len(METHODS)]
    for r in rows:
        lines.append(
            f"| {r['row']} | " + " | ".join(f"{r[m]} | {r[f'{m}_paper']}" for m in METHODS) + " |"
        )
    return "\n".join(lines) + "\n"


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_tables(out: Path, runs: list[dict], paper: dict) -> list[Path]:
    scores, written = cells(runs), []
    for algo, k in sorted({(a, kk) for (a, kk, _, _) in scores}):
        rows = table_rows(algo, k, scores, paper)
        rows += totals(rows)
        name = f"{algo}" + (f"_K{k}" if k != 1 else "")
        tables = sorted({p[2] for (a, _, _), p in paper.items() if a == algo}, key=int)
        source = f"the paper's Table {', '.join(tables)}" if tables else "no paper table"
        title = f"{algo}, K = {k}: avg4 mean ± std (seeds) beside {source}"
        atomic_write(out / "tables" / f"{name}.md", markdown(title, rows))
        fields = ["row"] + [f for m in METHODS for f in (f"{m}_mean", f"{m}_paper")]
        lines = [",".join(fields)] + [",".join(_csv(r.get(f)) for f in fields) for r in rows]
        atomic_write(out / "tables" / f"{name}.csv", "\n".join(lines) + "\n")
        written += [out / "tables" / f"{name}.md", out / "tables" / f"{name}.csv"]
    return written


def _csv(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.3f}" if isinstance(v, float) else str(v).replace(",", ";")


# ----- figures -----
def write_figures(out: Path, runs: list[dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder, written = out / "figures", []
    folder.mkdir(parents=True, exist_ok=True)
    scores = cells(runs)
    for algo in sorted({a for (a, _, _, _) in scores}):
        written.append(_bars(plt, folder, algo, scores))
        written.append(_curves(plt, folder, algo, runs))
    if len({k for (_, k, _, _) in scores}) > 1:
        written.append(_versus_k(plt, folder, scores))
    return written


def _bars(plt, folder: Path, algo: str, scores: dict) -> Path:
    """Figure 1/2: per-domain sums of the mean scores, one bar per method."""
    domains = sorted({domain(r) for (a, k, r, _) in scores if a == algo and k == 1})
    fig, ax = plt.subplots(figsize=(2 + 2 * len(domains), 3.5))
    width = 0.8 / len(METHODS)
    for i, m in enumerate(METHODS):
        totals_ = [domain_sum(scores, algo, 1, m, d) for d in domains]
        ax.bar(np.arange(len(domains)) + i * width, totals_, width, label=m)
    ax.set_xticks(np.arange(len(domains)) + 0.4 - width / 2, domains)
    ax.set_ylabel("sum of normalized scores (avg4)")
    ax.set_title(f"{algo}: aggregate scores per domain")
    ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{algo}_aggregate.png")


def domain_sum(scores: dict, algo: str, k: int, method: str, d: str | None) -> float:
    """Sum over the rows of domain d (all rows: None) of the mean score of one method."""
    return sum(
        float(np.mean(v))
        for (a, kk, r, m), v in scores.items()
        if a == algo and kk == k and m == method and (d is None or domain(r) == d)
    )


def _curves(plt, folder: Path, algo: str, runs: list[dict]) -> Path:
    """Figures 2-3: normalized score per evaluation, mean ± std band over seeds, per dataset."""
    mine = [r for r in runs if learner(r) == algo and r.get("config", {}).get("n_experts", 1) == 1]
    rows = sorted({paper_row(r["env"]) for r in mine})
    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.2), squeeze=False)
    for ax, row in zip(axes[0], rows, strict=True):
        for m in METHODS:
            group = [r for r in mine if paper_row(r["env"]) == row and r["reward"] == m]
            if not group:
                continue
            steps = [h["step"] for h in group[0]["normalized_scores"]]
            same = [r for r in group if len(r["normalized_scores"]) == len(steps)]
            ys = np.array([[h["normalized_score"] for h in r["normalized_scores"]] for r in same])
            mean, std = ys.mean(0), ys.std(0)
            ax.plot(steps, mean, label=f"{m} ({len(ys)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(row, fontsize=9)
        ax.set_xlabel("updates")
        ax.set_ylabel("normalized score")
        ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{algo}_curves.png")


def _versus_k(plt, folder: Path, scores: dict) -> Path:
    """Figure 4: the sum over datasets of the mean score, against the number of experts K."""
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for m in IRL:
        ks = sorted({k for (a, k, _, mm) in scores if mm == m and a == "iql"})
        ys = [domain_sum(scores, "iql", k, m, None) for k in ks]
        if ks:
            ax.plot(ks, ys, marker="o", label=m)
    ax.set_xlabel("number of experts K")
    ax.set_ylabel("sum of normalized scores (avg4)")
    ax.set_title("IQL: score against K")
    ax.legend(fontsize=7)
    return _save(plt, fig, folder / "iql_versus_K.png")


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results", help="folder searched for summary.json files")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    args = p.parse_args(argv)
    out = Path(args.out)
    runs = load_summaries(out)
    if not runs:
        raise SystemExit(f"results.py: no finished summary.json under {out}")
    written = write_tables(out, runs, load_paper())
    written += [] if args.no_figures else write_figures(out, runs)
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
