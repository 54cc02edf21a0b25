"""Turn the summary.json files under a results folder into the paper's tables and figures.

    python results.py --out results   # writes results/tables/*.md|csv and results/figures/*.png

One table per experiment: a learner as configured (IQL Table 2, IQL with Euclidean costs Table 4,
ReBRAC Tables 5-7, TD3+BC Table 8, DrQ-v2 Table 12 on pixels; bf16 runs and DrQ-v2 on states get
tables of their own), a number of experts K and a step budget. Rows are datasets or tasks in the
paper's order, columns rewards; a cell is "mean ± std (seeds)" of avg4 (the mean of the last four
evaluations) over the seeds of ONE configuration, beside the paper's number (`paper/scores.csv`).

What makes a cell: runs of the same learner, dataset, reward, K, step budget and resolved
hyperparameters (the `config` of summary.json, less the fields listed in NOT_RESULT), one run per
seed. Everything else is left out and named, in one line each, in `tables/excluded.md` and on
stderr: unreadable or unfinished summaries, NaN scores, a seed found twice, runs of other settings
than the cell's, and `rebrac.py --grid` runs (their own table is the grid's grid.md).

Totals add the same rows on both sides: per domain, the rows on which every reward in the table has
a score, beside the paper's sum over those rows ("k of n rows"). A score is bold when it is within
BOLD_POINTS normalized points (5% of the 0-100 scale the paper reports) of its row's best IRL score.
Figures: per-domain totals (Figure 1), learning curves with seed bands (Figures 2-3) and the score
against the number of experts K (Figure 4).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
PAPER = ROOT / "paper" / "scores.csv"
METHODS = ("oracle", "ot", "temporalOT", "segMatch", "minDist")  # the paper's columns, in order
NOT_IRL = ("oracle", "bc")  # never highlighted
BOLD_POINTS = 5.0  # PAPER: bold marks the best; we bold within 5 points of it (works for any sign)
# Config fields that change no result: where a run writes, how fast it runs, how it was started.
# The learners' --resume checks skip the same fields (bookkeeping.UNCHECKED and their own).
NOT_RESULT = {"out", "dataset", "device", "resume", "threads", "log_every", "seed", "seeds"}
NOT_RESULT |= {"compile", "grid", "grid_seeds", "capture_video", "demo_dir", "deterministic"}
NOT_RESULT |= {"overwrite", "track", "wandb_project", "wandb_entity"}
DOMAINS = {"hopper": "MuJoCo", "halfcheetah": "MuJoCo", "walker2d": "MuJoCo", "pen": "Adroit"}
DOMAINS |= {"door": "Adroit", "hammer": "Adroit", "relocate": "Adroit", "antmaze": "Antmaze"}
# MetaWorld task -> the paper's row name (Table 12 writes the v2 names, basketball v3).
METAWORLD = {t: f"{t}-v2" for t in ("window-open", "door-open", "door-lock", "push", "stick-push")}
METAWORLD |= {t: f"{t}-v2" for t in ("button-press-topdown", "hand-insert", "lever-pull")}
METAWORLD["basketball"] = "basketball-v3"


class UsageError(Exception):
    """A bad flag or an empty results folder: one line, exit code 2."""


# ----- names -----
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


def row_label(env: str) -> str:
    """The row's name in a table: the paper's, marked when the data are not D4RL's."""
    if env.endswith("-local"):
        return f"{paper_row(env)} (local data)"
    return f"{paper_row(env)} (Minari)" if env.count("/") == 2 else paper_row(env)


def domain(row: str) -> str:
    if row in METAWORLD.values():
        return "Metaworld"
    return DOMAINS.get(row.split("-")[0], "other")


def learner(summary: dict) -> str:
    """The experiment a run belongs to: its algo (drqv2 names its observation and cost modes:
    drqv2 is states, drqv2-pixels-resnet the paper's Table 12 setting), with -euclidean (Table 4)
    and -bf16 when they were used."""
    config, name = summary.get("config", {}), summary["algo"]
    if name == "drqv2" and summary.get("obs", config.get("obs")) == "pixels":  # older summaries
        name += "-pixels" + ("-resnet" if config.get("cost_features") == "resnet" else "")
    name += "-euclidean" if config.get("metric") == "euclidean" else ""
    return name + ("-bf16" if config.get("precision") == "bf16" else "")


def paper_algo(name: str) -> str:
    """The paper's table a learner is shown beside (bf16 and DrQ-v2's other modes included)."""
    name = name.removesuffix("-bf16")
    for algo in ("drqv2", "td3bc"):  # td3bc-tuned: the ReBRAC repo's tuned TD3+BC coefficients
        if name.startswith(algo):
            return algo
    return name


def paper_setting(name: str) -> bool:
    """Whether the learner ran as the paper did (its table's numbers are the same experiment)."""
    return name == paper_algo(name) != "drqv2" or name == "drqv2-pixels-resnet"


def budget(steps: int) -> str:
    """1000000 -> 1M, 100000 -> 100k, 60 -> 60."""
    for unit, size in (("M", 10**6), ("k", 10**3)):
        if steps >= size and steps % size == 0:
            return f"{steps // size}{unit}"
    return str(steps)


# ----- reading the runs -----
@dataclass
class Run:
    path: str  # run folder, relative to --out
    summary: dict
    table: tuple  # (learner, K, total steps)
    env: str
    reward: str
    seed: int
    config_hash: str
    score: float | None  # avg4; None when not finished or not finite


def config_hash(config: dict) -> str:
    kept = {k: v for k, v in sorted(config.items()) if k not in NOT_RESULT}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:12]


def read_run(path: Path, out: Path) -> tuple[Run | None, str | None]:
    """One summary.json -> (the run, why it is left out); an unreadable file gives no run."""
    folder = str(path.parent.relative_to(out))
    try:
        s = json.loads(path.read_text())
        config, steps = s.get("config", {}), int(s["total_steps"])
        run = Run(
            folder,
            s,
            (learner(s), int(config.get("n_experts", 1)), steps),
            s["env"],
            s["reward"],
            int(s["seed"]),
            config_hash(config),
            None,
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        return None, f"unreadable summary.json ({type(e).__name__}: {str(e)[:80]})"
    if any(part.startswith("grid__") for part in Path(folder).parts):
        return run, "a rebrac.py --grid run (see its grid.md; grid runs stay out of the tables)"
    if s.get("steps", 0) < steps:
        return run, f"unfinished ({s.get('steps', 0)} of {steps} steps)"
    score = s.get("success_rate_avg4", s.get("normalized_score_avg4"))
    if not isinstance(score, int | float) or not math.isfinite(score):
        return run, f"no finite score (avg4 = {score})"
    run.score = float(score)
    return run, None


def load_runs(out: Path) -> tuple[list[Run], list[tuple[str, str, tuple | None]]]:
    """(the runs of the cells, the left-out ones as (folder, why, table)), one run per seed."""
    kept, excluded = [], []
    for path in sorted(out.rglob("summary.json")):
        run, why = read_run(path, out)
        if why is None:
            kept.append(run)
        else:
            folder = str(path.parent.relative_to(out)) if run is None else run.path
            excluded.append((folder, why, run.table if run else None))
    cells = defaultdict(list)
    for run in kept:
        cells[(run.table, run.env, run.reward)].append(run)
    runs = []
    for group in cells.values():
        chosen, left = one_configuration(group)
        runs += chosen
        excluded += left
    return runs, sorted(excluded, key=lambda e: e[0])


def one_configuration(group: list[Run]) -> tuple[list[Run], list]:
    """A cell's runs: the configuration with the most seeds (then the first folder), one run per
    seed; the others are left out with the reason."""
    by_config = defaultdict(list)
    for run in group:
        by_config[run.config_hash].append(run)
    best = max(by_config.values(), key=lambda rs: (len({r.seed for r in rs}), -group.index(rs[0])))
    chosen, left, seen = [], [], {}
    for run in best:
        if run.seed in seen:
            left.append((run.path, f"seed {run.seed} twice: {seen[run.seed]} is used", run.table))
        else:
            seen[run.seed] = run.path
            chosen.append(run)
    for runs in by_config.values():
        if runs is not best:
            why = (
                f"other settings than the cell's {len(chosen)} run(s): {differs(runs[0], best[0])}"
            )
            left += [(r.path, why, r.table) for r in runs]
    return chosen, left


def differs(a: Run, b: Run) -> str:
    ca, cb = a.summary.get("config", {}), b.summary.get("config", {})
    keys = sorted(k for k in set(ca) | set(cb) if k not in NOT_RESULT and ca.get(k) != cb.get(k))
    return ", ".join(f"{k} {ca.get(k)} vs {cb.get(k)}" for k in keys[:4]) or "(none named)"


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


# ----- one table -----
def num(v: float) -> str:
    """1 decimal, and two significant digits below 1 (Adroit's 0.03 must not print as 0.0)."""
    if v == 0 or abs(v) >= 1:
        return f"{v:.1f}"
    return f"{v:.2g}"


def fmt(values: list[float]) -> str:
    """mean ± population std (ddof 0) (seeds); a single seed has no spread: n/a."""
    spread = num(float(np.std(values))) if len(values) > 1 else "n/a"
    return f"{num(float(np.mean(values)))} ± {spread} ({len(values)})"


@dataclass
class Table:
    name: str  # file stem: iql_100k, iql_K10_100k, drqv2-state_100k
    learner: str
    k: int
    steps: int
    methods: list[str]  # columns: the paper's, then rewards it has no column for
    rows: list[dict]  # per dataset: env, label, domain, in_paper, and per method ours / paper
    totals: list[dict]
    excluded: list[tuple[str, str]]
    paper_tables: list[str]  # the paper's tables of the learner's algo


def build_table(key: tuple, runs: list[Run], paper: dict, excluded: list) -> Table:
    name_, k, steps = key
    algo = paper_algo(name_)
    scores = defaultdict(list)
    for r in runs:
        scores[(r.env, r.reward)].append(r.score)
    rewards = {m for (_, m) in scores}
    methods = [m for m in METHODS] + sorted(rewards - set(METHODS))
    order = _paper_order(paper)
    rows = []
    for env in sorted({e for (e, _) in scores}, key=lambda e: (order(paper_row(e)), e)):
        row = paper_row(env)
        in_paper = k == 1 and any((algo, row, m) in paper for m in METHODS)
        entry = {"env": env, "label": row_label(env), "domain": domain(row), "in_paper": in_paper}
        for m in methods:
            entry[m] = scores.get((env, m))
            p = paper.get((algo, row, m)) if in_paper else None
            entry[f"{m}_paper"] = None if p is None else p[0]
        rows.append(entry)
    totals = domain_totals(rows, methods, paper, algo)
    left = [(path, why) for path, why, table in excluded if table == key]
    stem = name_ + (f"_K{k}" if k != 1 else "") + f"_{budget(steps)}"
    source = sorted({p[2] for (a, _, _), p in paper.items() if a == algo}, key=int)
    return Table(stem, name_, k, steps, methods, rows, totals, left, source)


def _paper_order(paper: dict):
    order = {}
    for _, row, _ in paper:
        order.setdefault(row, len(order))
    return lambda row: order.get(row, len(order))


def domain_totals(rows: list[dict], methods: list[str], paper: dict, algo: str) -> list[dict]:
    """Per domain and data source, sums over the same rows for every method: the rows on which
    each paper method that has a score in the domain has one; the paper's sum over those rows."""
    groups = defaultdict(list)
    for r in rows:
        if r["in_paper"]:
            groups[(r["domain"], r["env"].endswith("-local"))].append(r)
    out = []
    for (dom, local), group in groups.items():
        present = [m for m in METHODS if any(r[m] for r in group)]
        full = [r for r in group if all(r[m] for m in present)]
        n = len({row for (a, row, _) in paper if a == algo and domain(row) == dom})
        label = f"{dom} total{' (local data)' if local else ''}, {len(full)} of {n} rows"
        entry = {"env": "", "label": label, "domain": dom, "in_paper": True}
        for m in methods:
            theirs = [r[f"{m}_paper"] for r in full]
            entry[m] = sum(float(np.mean(r[m])) for r in full) if m in present and full else None
            complete = m in present and full and all(v is not None for v in theirs)
            entry[f"{m}_paper"] = sum(theirs) if complete else None
        out.append(entry)
    return out


def bold_set(row: dict, methods: list[str]) -> set[str]:
    means = {m: float(np.mean(row[m])) for m in methods if m not in NOT_IRL and row[m]}
    if not means:
        return set()
    best = max(means.values())
    return {m for m, v in means.items() if v >= best - BOLD_POINTS}


def markdown(t: Table) -> str:
    local = any(r["env"].endswith("-local") for r in t.rows)
    source = t.paper_tables
    if t.k != 1:
        paper_head = f"no paper numbers for K = {t.k} (Fig. 4 shows them as a figure only)"
    elif source:
        paper_head = f"beside the paper's Table {', '.join(source)}"
        if not paper_setting(t.learner):
            paper_head += f" ({paper_algo(t.learner)}'s numbers: the paper ran another setting)"
    else:
        paper_head = "no paper table"
    lines = [
        f"# {t.learner}, K = {t.k}, {budget(t.steps)} steps: avg4 {paper_head}",
        "",
        "Cells: mean ± population std (ddof 0; the paper does not say which) (seeds) of avg4. "
        f"**Bold**: within {BOLD_POINTS:g} normalized points of the row's best IRL score.",
    ]
    if local:
        lines.append(
            "Rows marked (local data) are this project's datasets; their paper column is D4RL's "
            "number for the nearest dataset, not the same experiment."
        )
    lines += ["", "| dataset | " + " | ".join(f"{m} | paper" for m in t.methods) + " |"]
    lines.append("|---|" + "---|---|" * len(t.methods))
    for r in t.rows:
        bold = bold_set(r, t.methods)
        cells = []
        for m in t.methods:
            cell = fmt(r[m]) if r[m] else ""
            cells += [f"**{cell}**" if m in bold else cell, _paper(r[f"{m}_paper"])]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    for r in t.totals:
        cells = [c for m in t.methods for c in (_total(r[m]), _paper(r[f"{m}_paper"]))]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    if t.excluded:
        lines += ["", f"Excluded: {len(t.excluded)} run(s) ({why_counts(t.excluded)}); "]
        lines[-1] += "see excluded.md."
    return "\n".join(lines) + "\n"


def _paper(v: float | None) -> str:
    return "" if v is None else f"{v:.2f}"


def _total(v: float | None) -> str:
    return "" if v is None else num(v)


def why_counts(excluded: list[tuple[str, str]]) -> str:
    counts = defaultdict(int)
    for _, why in excluded:
        counts[why.split(" (")[0].split(":")[0]] += 1
    return ", ".join(f"{n} {why}" for why, n in sorted(counts.items()))


def csv_text(t: Table) -> str:
    fields = ["row", "dataset"]
    fields += [f"{m}_{x}" for m in t.methods for x in ("mean", "std", "seeds", "paper")]
    lines = [",".join(fields)]
    for r in t.rows + t.totals:
        values = [r["label"], r["env"]]
        for m in t.methods:
            v = r[m]
            if isinstance(v, list):
                values += [_csv(float(np.mean(v))), _csv(float(np.std(v))), str(len(v))]
            else:
                values += [_csv(v), "", ""]
            values.append(_csv(r[f"{m}_paper"]))
        lines.append(",".join(v.replace(",", ";") for v in values))
    return "\n".join(lines) + "\n"


def _csv(v) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def atomic_write(path: Path, text: str) -> None:
    """bookkeeping.atomic_write for text, kept here so that results.py imports no torch."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def tables(runs: list[Run], excluded: list, paper: dict) -> list[Table]:
    by_table = defaultdict(list)
    for r in runs:
        by_table[r.table].append(r)
    return [build_table(key, by_table[key], paper, excluded) for key in sorted(by_table)]


def write_tables(out: Path, all_tables: list[Table], excluded: list) -> list[Path]:
    written = []
    for t in all_tables:
        atomic_write(out / "tables" / f"{t.name}.md", markdown(t))
        atomic_write(out / "tables" / f"{t.name}.csv", csv_text(t))
        written += [out / "tables" / f"{t.name}.md", out / "tables" / f"{t.name}.csv"]
    lines = ["# Runs left out of the tables", ""]
    lines += [f"- `{path}`: {why}" for path, why, _ in excluded] or ["None."]
    atomic_write(out / "tables" / "excluded.md", "\n".join(lines) + "\n")
    return written + [out / "tables" / "excluded.md"]


# ----- figures -----
def write_figures(out: Path, all_tables: list[Table], runs: list[Run]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder, written = out / "figures", []
    folder.mkdir(parents=True, exist_ok=True)
    for t in all_tables:
        if t.k == 1 and t.totals:
            written.append(_bars(plt, folder, t))
        if t.k == 1:
            written.append(_curves(plt, folder, t, runs))
    for learner_, steps in sorted({(t.learner, t.steps) for t in all_tables}):
        same = [t for t in all_tables if (t.learner, t.steps) == (learner_, steps)]
        if len(same) > 1:
            written.append(_versus_k(plt, folder, same))
    return written


def _bars(plt, folder: Path, t: Table) -> Path:
    """Figure 1: per-domain totals over the same rows, one bar per method."""
    fig, ax = plt.subplots(figsize=(2 + 2 * len(t.totals), 3.5))
    methods = [m for m in t.methods if any(r[m] is not None for r in t.totals)]
    width = 0.8 / max(len(methods), 1)
    for i, m in enumerate(methods):
        values = [r[m] or 0.0 for r in t.totals]
        ax.bar(np.arange(len(t.totals)) + i * width, values, width, label=m)
    ax.set_xticks(np.arange(len(t.totals)) + 0.4 - width / 2, [r["label"] for r in t.totals])
    ax.tick_params(axis="x", labelsize=7)
    ax.set_ylabel("sum of normalized scores (avg4)")
    ax.set_title(f"{t.learner}, {budget(t.steps)} steps: totals per domain", fontsize=9)
    ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{t.name}_aggregate.png")


def _curves(plt, folder: Path, t: Table, runs: list[Run]) -> Path:
    """Figures 2-3: the score per evaluation, mean ± std band over seeds, per dataset."""
    mine = [r for r in runs if r.table == (t.learner, t.k, t.steps)]
    fig, axes = plt.subplots(1, len(t.rows), figsize=(4 * len(t.rows), 3.2), squeeze=False)
    for ax, row in zip(axes[0], t.rows, strict=True):
        for m in t.methods:
            group = [r for r in mine if r.env == row["env"] and r.reward == m]
            if not group:
                continue
            steps, ys = curve(group)
            mean, std = ys.mean(0), ys.std(0)
            ax.plot(steps, mean, label=f"{m} ({len(ys)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(row["label"], fontsize=9)
        ax.set_xlabel("steps")
        ax.set_ylabel("score")
        ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{t.name}_curves.png")


def curve(group: list[Run]) -> tuple[list[int], np.ndarray]:
    """The evaluation steps and the (seeds, evaluations) scores of one cell (the seeds evaluated
    at the first seed's steps)."""
    history = [r.summary.get("normalized_scores") or [] for r in group]
    steps = [h["step"] for h in history[0]]
    ys = [
        [h["normalized_score"] for h in hist]
        for hist in history
        if [h["step"] for h in hist] == steps
    ]
    return steps, np.array(ys, dtype=float)


def _versus_k(plt, folder: Path, same: list[Table]) -> Path:
    """Figure 4: the sum over the datasets every K has (each reward), against K."""
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    by_k = {t.k: {r["env"]: r for r in t.rows} for t in same}
    for m in [m for m in same[0].methods if m not in NOT_IRL]:
        envs = set.intersection(
            *({e for e, r in rows.items() if r.get(m)} for rows in by_k.values())
        )
        if not envs:
            continue
        ks = sorted(by_k)
        ys = [sum(float(np.mean(by_k[k][e][m])) for e in envs) for k in ks]
        label = f"{m} ({len(envs)} dataset{'s' * (len(envs) > 1)})"
        ax.plot(ks, ys, marker="o", label=label)
    ax.set_xlabel("number of experts K")
    ax.set_ylabel("sum of normalized scores (avg4)")
    ax.set_title(f"{same[0].learner}, {budget(same[0].steps)} steps: score against K", fontsize=9)
    ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{same[0].learner}_{budget(same[0].steps)}_versus_K.png")


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=110, metadata={"Software": None})
    plt.close(fig)
    os.replace(tmp, path)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results", help="folder searched for summary.json files")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    args = p.parse_args(argv)
    out = Path(args.out)
    if not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    runs, excluded = load_runs(out)
    for path, why, _ in excluded:
        print(f"results.py: left out {out / path}: {why}", file=sys.stderr)
    if not runs:
        raise UsageError(f"no finished summary.json under {out} ({len(excluded)} left out)")
    all_tables = tables(runs, excluded, load_paper())
    written = write_tables(out, all_tables, excluded)
    written += [] if args.no_figures else write_figures(out, all_tables, runs)
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    try:
        main()
    except UsageError as e:
        print(f"results.py: error: {e}", file=sys.stderr)
        sys.exit(2)
