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
stderr: unreadable or unfinished summaries (a summary.json that is no regular file, a FIFO say,
is unreadable), NaN scores, an algo, dataset or reward that is no name (a path: names become file
names), a seed found twice, runs of other settings than the cell's, and `rebrac_grid.py` runs
(their own table is the grid's grid.md).

Totals add the same rows on both sides: per domain, the rows on which every reward in the table has
a score, beside the paper's sum over those rows ("k of n rows"). A score is bold when it is within
BOLD_POINTS normalized points (5% of the 0-100 scale the paper reports) of its row's best IRL score.
Figures: per-domain totals (Figure 1), learning curves with seed bands (Figures 2-3), the score
against the number of experts K (Figure 4) and performance profiles.

Statistics (rliable): per table and reward, the mean and IQM over its (dataset, seed) runs, P(X >
OT) and P(X > oracle), and per dataset the difference of means, each with a 95% stratified-
bootstrap interval (`tables/statistics.md`); from them the paper's five claims are decided by the
rules of docs/results.md (`tables/verdicts.md`). The bootstrap is seeded: a rerun writes the same
bytes. The statistics and the rules are verdicts.py's; the records and names both read are
records.py's. The README's results block is `tables/headline.md`: a table per learner (mean ±
std per cell) and the verdict matrix (claim × learner: the verdict, the interval that decides it,
what it hinges on).
Online runs: each run's MetaWorld dense return (first and last four evaluations, its change, its
highest) beside its success rate, in `tables/online_progress.md`.
"""

from __future__ import annotations

import argparse
import csv
import errno
import hashlib
import json
import math
import os
import re
import stat
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

import verdicts
from otirl_min import ONLINE_REWARDS, REWARDS
from records import (
    BOLD_POINTS,
    METHODS,
    NAMES,
    Run,
    Table,
    budget,
    domain,
    learner,
    num,
    paper_algo,
    paper_row,
    paper_setting,
    row_label,
)

ROOT = Path(__file__).resolve().parent
PAPER = ROOT / "paper" / "scores.csv"
NOT_IRL = ("oracle", "bc")  # never highlighted
# Config fields that change no result: where a run writes, how fast it runs, how it was started.
# The learners' --resume checks skip the same fields (bookkeeping.UNCHECKED and their own).
NOT_RESULT = {"out", "dataset", "device", "resume", "threads", "log_every", "seed", "seeds"}
NOT_RESULT |= {"compile", "grid", "grid_seeds", "capture_video", "demo_dir", "deterministic"}
NOT_RESULT |= {"overwrite", "track", "wandb_project", "wandb_entity"}
NOT_RESULT |= {"preset"}  # a preset is the values it resolves to (recorded too) and its algo tag


class UsageError(Exception):
    """A bad flag or an empty results folder: one line, exit code 2."""


# ----- reading the runs -----
# Fields added after runs were recorded without them, at the value those runs had: a record that
# lacks one and a record that holds that value are the same configuration (drqv2's metric).
ADDED_LATER = {"metric": "cosine"}


def config_hash(config: dict) -> str:
    kept = {k: v for k, v in sorted(config.items())
            if k not in NOT_RESULT and ADDED_LATER.get(k, object()) != v}  # fmt: skip
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:12]


SCORE_LIMIT = 1e4  # |score| beyond this is no normalized score (or success rate) but a broken file
STEP_LIMIT = 10**12  # total_steps beyond this is no run but a broken file (it names a table)
K_LIMIT = 10**6  # n_experts beyond this, the same
# The names a summary gives that reach a file name (tables/<algo>_<budget>.md, figures/<algo>_*.png)
# or a table's rows and columns: a summary is data, so they are checked, never written as they
# come. A learner is lowercase letters, digits, '.' and '-' (no '_', which joins a table's name to
# its K and budget; no path separator; no leading dot; no upper case, which a case-insensitive
# file system would merge); a dataset id is such parts (any case) with at most two '/' (Minari's
# ids); a reward is one the labelers know.
LEARNER_NAME = re.compile(r"[a-z0-9][a-z0-9.-]{0,63}")
DATASET_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}(/[A-Za-z0-9][A-Za-z0-9._-]{0,63}){0,2}")
# drqv2's --reward dense: MetaWorld's dense reward, a capacity reference (its own column)
TRUE_ONLINE = ("dense",)
KNOWN_REWARDS = (*REWARDS, *(r for r in ONLINE_REWARDS if r not in REWARDS), *TRUE_ONLINE)


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_score(v) -> bool:
    """A number that can be a score: not a bool (JSON true), finite, within SCORE_LIMIT."""
    return isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= SCORE_LIMIT


def bad_field(s: dict) -> str | None:
    """Why a summary's fields cannot be tabulated (types and ranges), or None."""
    for key in ("total_steps", "steps", "seed"):
        if not is_int(s.get(key)) or s[key] < 0:
            return f"{key} is {s.get(key)!r}, not an integer >= 0"
    if s["total_steps"] > STEP_LIMIT:
        return f"total_steps is beyond {STEP_LIMIT:.0e}"
    if not isinstance(s.get("config", {}), dict):
        return "config is not a JSON object"
    k = s.get("config", {}).get("n_experts", 1)
    if not is_int(k) or not 1 <= k <= K_LIMIT:
        return f"config n_experts is {shown(k)}, not an integer in [1, {K_LIMIT:.0e}]"
    history = s.get("normalized_scores") or []
    if not isinstance(history, list) or not all(
        isinstance(h, dict) and is_int(h.get("step")) and is_score(h.get("normalized_score"))
        for h in history
    ):
        return (
            f"normalized_scores holds an entry that is not a step and a score in ±{SCORE_LIMIT:g}"
        )
    return None


def shown(v) -> str:
    """A value from a file, in a message: its repr, cut at 60 characters."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def bad_name(s: dict) -> str | None:
    """Why a summary's algo, env or reward cannot name a table, a figure, a row or a column."""
    checks = (
        ("algo", lambda v: LEARNER_NAME.fullmatch(v), "lowercase letters, digits, '.' and '-'"),
        ("env", lambda v: DATASET_ID.fullmatch(v), "a dataset or task id"),
        ("reward", lambda v: v in KNOWN_REWARDS, f"one of {', '.join(KNOWN_REWARDS)}"),
    )
    for key, fits, what in checks:
        v = s.get(key)
        if not isinstance(v, str) or not fits(v):
            return f"{key} is {shown(v)}, not {what}"
    return None


KINDS = {stat.S_ISDIR: "a folder", stat.S_ISFIFO: "a FIFO", stat.S_ISCHR: "a character device"}
KINDS |= {stat.S_ISBLK: "a block device", stat.S_ISSOCK: "a socket"}


def read_regular(path: Path) -> str:
    """The text of a regular file; anything else (a FIFO, whose read blocks until a writer comes,
    a device, a folder) is a ValueError. Opened without blocking, then checked: no race."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in KINDS.items() if test(mode)), "another kind")
            raise ValueError(f"{kind}, not a regular file")
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read().decode()
    finally:
        os.close(fd)


def read_run(path: Path, out: Path) -> tuple[Run | None, str | None]:
    """One summary.json -> (the run, why it is left out); an unreadable file gives no run."""
    folder = str(path.parent.relative_to(out))
    try:
        s = json.loads(read_regular(path))
        if not isinstance(s, dict):
            raise TypeError("not a JSON object")
        if (why := bad_field(s)) is not None:
            return None, f"unreadable summary.json ({why})"
        if (why := bad_name(s)) is not None:
            return None, f"a name results.py does not write ({why})"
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
        return run, "a rebrac_grid.py run (see its grid.md; grid runs stay out of the tables)"
    if s.get("steps", 0) < steps:
        return run, f"unfinished ({s.get('steps', 0)} of {steps} steps)"
    score = s.get("success_rate_avg4", s.get("normalized_score_avg4"))
    if not is_score(score) or not math.isfinite(score):
        return run, f"no finite score within ±{SCORE_LIMIT:g} (avg4 = {score!r})"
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
def fmt(values: list[float], show=num) -> str:
    """mean ± population std (ddof 0) (seeds); a single seed has no spread: n/a."""
    spread = show(float(np.std(values))) if len(values) > 1 else "n/a"
    return f"{show(float(np.mean(values)))} ± {spread} ({len(values)})"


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
    write_atomically(path, lambda tmp: tmp.write_text(text))


# A write that fails for the place, not the code: one line naming the path (a UsageError).
NO_SPACE = "no space left on its device"
CANNOT_WRITE = {errno.ENOSPC: NO_SPACE, errno.EDQUOT: NO_SPACE}
CANNOT_WRITE[errno.EROFS] = (
    "its file system is read-only (copy the folder to a writable place and run results.py --out "
    "there)"
)


def one_line_write_errors(path: Path, action):
    """action(); a full disk or a read-only file system at path is a UsageError."""
    try:
        return action()
    except OSError as e:
        if e.errno in CANNOT_WRITE:
            raise UsageError(f"cannot write {path}: {CANNOT_WRITE[e.errno]}") from e
        raise


def make_folder(folder: Path) -> None:
    one_line_write_errors(folder, lambda: folder.mkdir(parents=True, exist_ok=True))


def write_atomically(path: Path, write) -> None:
    """write(tmp), then rename onto path; a full disk is one line; no temporary is left behind."""
    make_folder(path.parent)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")

    def write_then_rename() -> None:
        write(tmp)
        os.replace(tmp, path)

    try:
        one_line_write_errors(path, write_then_rename)
    finally:
        if os.path.lexists(tmp):  # (unlink fails on a read-only file system, missing file or not)
            tmp.unlink()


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


# ----- statistics and the claims' verdicts (verdicts.py decides them; written here) -----
def write_statistics(out: Path, all_tables: list[Table], runs: list[Run], references: dict):
    """tables/statistics.md (every table's intervals), tables/verdicts.md (the claims) and
    tables/headline.md (the README's results block: a table per learner, the verdict matrix)."""
    all_stats = {t.name: verdicts.statistics(t, runs) for t in all_tables}
    text = "# Aggregates with 95% stratified-bootstrap intervals (rliable)\n\n"
    text += (f"{verdicts.REPS} replications, seed {verdicts.CI_SEED}; a run is one (dataset, seed) "
             "avg4 score. "
             "IQM: the interquartile mean. P(X > Y): the probability that a run of X scores above "
             "a run of Y on the same dataset, averaged over datasets.\n\n")  # fmt: skip
    text += "\n".join(verdicts.statistics_markdown(st) for st in all_stats.values())
    paths = [out / "tables" / "statistics.md", out / "tables" / "verdicts.md"]
    atomic_write(paths[0], text)
    found = verdicts.verdicts(all_tables, all_stats, runs)
    avg4 = lambda run: progress_avg4(run, references)  # noqa: E731
    on_progress = verdicts.progress_verdicts(all_tables, runs, avg4)
    atomic_write(paths[1], verdicts.verdicts_markdown(found, on_progress))
    paths.append(out / "tables" / "headline.md")
    headline = headline_markdown(all_tables, runs, references)
    atomic_write(paths[2], headline + "\n" + verdicts.verdict_matrix_markdown(found, on_progress))
    return paths


# ----- the README's results block: one table per learner, then the verdict matrix -----
LEARNERS = {"iql": "IQL", "rebrac-tuned": "ReBRAC (`--preset tuned`)", "td3bc": "TD3+BC",
            "drqv2": "DrQ-v2, MetaWorld, state observations"}  # fmt: skip


def learner_of(t: Table) -> str:
    return "drqv2" if t.learner.startswith("drqv2") else t.learner


def online_setting(algo: str, labeled: bool = True) -> str:
    """drqv2.algo_name's tags in words: observations, cost space (only where a labeler ran: the
    oracle and dense runs compare no states), width."""
    tags = algo.split("-")[1:]
    space = "z-scored" if "z" in tags else "ResNet" if "resnet" in tags else "raw"
    space += " euclidean" if "euclidean" in tags else " cosine"
    width = next((t[1:] for t in tags if t.startswith("h") and t[1:].isdigit()), "1024")
    obs = "pixels" if "pixels" in tags else "state"
    return f"{obs}, {space}, hidden {width}" if labeled else f"{obs}, hidden {width}"


def short(values: list[float]) -> str:
    """mean ± population std (seeds), one seed without a spread: the README's cells."""
    if len(values) == 1:
        return f"{num(values[0])} (1)"
    return f"{num(float(np.mean(values)))} ± {num(float(np.std(values)))} ({len(values)})"


def online_cell(t: Table, env: str, reward: str, runs: list[Run], references: dict) -> str:
    """success avg4, then progress avg4, each mean ± std (seeds), of one online cell."""
    cell = [r for r in runs if r.table == (t.learner, t.k, t.steps) and (r.env, r.reward) ==
            (env, reward)]  # fmt: skip
    if not cell:
        return ""
    success = short([r.score for r in cell])
    on_scale = [p for p in (progress_avg4(r, references) for r in cell) if p is not None]
    shown = short(on_scale).rsplit(" (", 1)[0] if len(on_scale) == len(cell) else "n/a"
    return f"{success} / {shown}"


def headline_markdown(all_tables: list[Table], runs: list[Run], references: dict) -> str:
    """Per learner one table, a row per dataset (and K, or online setting and budget), a cell per
    reward: the avg4 mean ± population std (seeds); online, success avg4 / progress avg4. Under
    each offline K = 1 table, its domain totals and the paper's over the same rows."""
    lines = []
    for family, title in LEARNERS.items():
        mine = [t for t in all_tables if learner_of(t) == family]
        if not mine:
            continue
        methods = [m for m in ORDER if any(m in t.methods for t in mine)]
        budgets = [budget(s) for s in sorted({t.steps for t in mine})]
        online = family == "drqv2"
        unit = ("success avg4 (%) / progress avg4 (0 random, 100 expert)" if online else
                "avg4 normalized score")  # fmt: skip
        lines += [f"**{title}**, {unit}, mean ± population std (seeds); "
                  f"{', '.join(budgets)} {'env steps' if online else 'updates'}:", "",
                  f"| {'task' if online else 'dataset'} | "
                  + " | ".join(NAMES.get(m, m) for m in methods) + " |",
                  "|---" * (len(methods) + 1) + "|"]  # fmt: skip
        for t in mine:
            for r in t.rows:
                labeled = any(r.get(m) for m in verdicts.LABELERS)
                setting = f", {online_setting(t.learner, labeled)}" if online else ""
                setting += f", {budget(t.steps)}" if online else ""
                setting += f", K = {t.k}" if t.k != 1 else ""
                if online:
                    cells = [online_cell(t, r["env"], m, runs, references) for m in methods]
                else:
                    cells = [short(r[m]) if r.get(m) else "" for m in methods]
                name = r["env"] if online else r["label"]  # online: the task run, not Table 12's
                lines.append(f"| {name}{setting} | " + " | ".join(cells) + " |")
            for tot in t.totals if not online else ():
                ours = [_total(tot.get(m)) for m in methods]
                theirs = [_paper(tot.get(f"{m}_paper")) for m in methods]
                source = ", ".join(f"Table {n}" for n in t.paper_tables)
                lines.append(f"| {tot['label']} | " + " | ".join(ours) + " |")
                lines.append(f"| the paper's same rows (D4RL, {source}, 1M updates) | "
                             + " | ".join(theirs) + " |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


# ----- online progress: the task's own dense return, beside the success rate -----
# Table 12 scores the success rate; at 0 success, MetaWorld's dense return (drqv2.py records it
# per evaluation) still shows whether a run moves toward the task, and on the scale of `progress`
# how far: 0 is a uniform-random policy, 100 the scripted expert (online_data.dense_reference).
REFERENCES = "dense_references.json"  # in --out: the scales of runs recorded before progress
ORDER = [*METHODS, *(r for r in KNOWN_REWARDS if r not in METHODS)]  # rows: the paper's first


def load_references(out: Path) -> dict:
    """task -> {expert, random} from <out>/dense_references.json (none: {}); a bad file is one
    line (it is data: read as JSON, checked)."""
    path = out / REFERENCES
    if not path.exists():
        return {}
    try:
        found = json.loads(read_regular(path))
        refs = {t: (float(r["expert"]), float(r["random"])) for t, r in found.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise UsageError(f"{path} is not a table of dense references ({type(e).__name__})") from e
    if not all(math.isfinite(e) and math.isfinite(r) and e > r for e, r in refs.values()):
        raise UsageError(f"{path}: every expert return must be finite and above the random one")
    return {t: {"expert": e, "random": r} for t, (e, r) in refs.items()}


def progress_series(run: Run, references: dict) -> list[float] | None:
    """A DrQ-v2 run's progress per evaluation: as recorded, else from its dense returns on the
    scale its summary or `references` gives; None without either."""
    ev = run.summary.get("evaluations") or []
    if ev and all(is_score(e.get("progress")) for e in ev):
        return [float(e["progress"]) for e in ev]
    ref = run.summary.get("dense_reference") or references.get(run.env)
    if not ev or not isinstance(ref, dict) or not all(is_score(e.get("dense_return")) for e in ev):
        return None
    low, high = ref.get("random"), ref.get("expert")
    if not (is_score(low) and is_score(high) and high > low):
        return None
    return [100.0 * (float(e["dense_return"]) - low) / (high - low) for e in ev]


def progress_avg4(run: Run, references: dict) -> float | None:
    """The mean progress of the last four evaluations (the avg4 of success, on progress)."""
    series = progress_series(run, references)
    return None if series is None else float(np.mean(series[-4:]))


def best(values: list[float], ev: list[dict]) -> tuple[float, int]:
    """The highest value and the env step of the first evaluation that reached it."""
    return max(values), ev[int(np.argmax(values))]["step"]


def progress(run: Run, references: dict) -> dict | None:
    """A DrQ-v2 run's success, progress and dense return over its evaluations; None for a run
    recorded before drqv2.py kept the dense return."""
    ev = run.summary.get("evaluations") or []
    if not ev or not all(is_score(e.get("dense_return")) for e in ev):
        return None
    dense = [float(e["dense_return"]) for e in ev]
    success = [float(e.get("success_rate", 0.0)) for e in ev]
    first, last = float(np.mean(dense[:4])), float(np.mean(dense[-4:]))
    series = progress_series(run, references)
    return {
        "evaluations": len(ev),
        "success": (max(success), ev[int(np.argmax(success))]["step"] if max(success) else None),
        "first4": first,
        "last4": last,
        "change": (last - first) / abs(first) if first else math.nan,
        "best": best(dense, ev),
        "progress": None if series is None else (float(np.mean(series[:4])),
                                                 float(np.mean(series[-4:])), best(series, ev)),
    }  # fmt: skip


def at(value: float, step: int | None) -> str:
    """A highest value and the env step of its evaluation (none for a run that never left 0)."""
    return f"{value:.2f}" if step is None else f"{value:.2f} ({step})"


def pct(change: float) -> str:
    """A relative change in whole percent; n/a where the first four evaluations summed to 0."""
    return "n/a" if math.isnan(change) else f"{change:+.0%}"


def two_decimals(v: float) -> str:
    """The dense returns of stick-push are ~4 per episode: 1 decimal would hide their change."""
    return f"{v:.2f}"


def progress_cells(p: dict) -> str:
    """A run's progress columns: first 4, last 4, highest (step); blank without a scale."""
    if p["progress"] is None:
        return "— | — | —"
    first, last, top = p["progress"]
    return f"{first:.2f} | {last:.2f} | {at(*top)}"


def progress_markdown(all_tables: list[Table], runs: list[Run], references: dict) -> str | None:
    """tables/online_progress.md: per online run, then per (task, reward) over seeds."""
    online = [t for t in all_tables if t.learner.startswith("drqv2")]
    lines = ["# Online runs: success, progress and MetaWorld's dense return per evaluation "
             "(results.py)", "",
             "Progress: 100 · (dense − random) / (expert − random), where random and expert are "
             "the mean dense returns per episode of a uniform-random policy and of the scripted "
             "expert under the evaluation's resets (online_data.dense_reference; for runs "
             f"recorded before it, {REFERENCES}): 0 is the random policy, 100 the expert. "
             "First 4 / last 4: the mean of the first and the last four evaluations; change: "
             "(last 4 − first 4) / |first 4| of the dense return. Highest: over all evaluations, "
             "with the env step of the first evaluation that reached it.", ""]  # fmt: skip
    found = False
    for t in online:
        rows = [
            (r, p)
            for r in runs
            if r.table == (t.learner, t.k, t.steps)
            if (p := progress(r, references)) is not None
        ]
        if not rows:
            continue
        found = True
        rows.sort(key=lambda rp: (rp[0].env, ORDER.index(rp[0].reward), rp[0].seed))
        lines += [f"## {t.learner}, {budget(t.steps)} steps", "",
                  "| task | reward | seed | evaluations | success avg4 | highest success (step) | "
                  "progress first 4 | progress last 4 | highest progress (step) | "
                  "dense first 4 | dense last 4 | change | highest dense (step) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r, p in rows:
            lines.append(f"| {r.env} | {NAMES[r.reward]} | {r.seed} | {p['evaluations']} | "
                         f"{r.score:.2f} | {at(*p['success'])} | {progress_cells(p)} | "
                         f"{p['first4']:.2f} | {p['last4']:.2f} | {pct(p['change'])} | "
                         f"{at(*p['best'])} |")  # fmt: skip
        cells = defaultdict(list)
        for r, p in rows:
            cells[(r.env, r.reward)].append((r, p))
        lines += ["", "| task | reward | success avg4: mean ± std (seeds) | progress last 4: "
                  "mean ± std | dense last 4: mean ± std | change: mean |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for (env, reward), rps in cells.items():
            ps = [p for _, p in rps]
            change, last4 = float(np.mean([p["change"] for p in ps])), [p["last4"] for p in ps]
            prog = [p["progress"][1] for p in ps if p["progress"] is not None]
            shown = fmt(prog, two_decimals) if len(prog) == len(ps) else "—"
            success = fmt([r.score for r, _ in rps], two_decimals)
            lines.append(f"| {env} | {NAMES[reward]} | {success} | {shown} | "
                         f"{fmt(last4, two_decimals)} | {pct(change)} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines) if found else None


def write_progress(out: Path, all_tables: list[Table], runs: list[Run], references: dict):
    text = progress_markdown(all_tables, runs, references)
    if text is None:
        return []
    atomic_write(out / "tables" / "online_progress.md", text)
    return [out / "tables" / "online_progress.md"]


# ----- figures -----
def write_figures(out: Path, all_tables: list[Table], runs: list[Run]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder, written = out / "figures", []
    make_folder(folder)
    for t in all_tables:
        if t.k == 1 and t.totals:
            written.append(_bars(plt, folder, t))
        if t.k == 1:
            written.append(_curves(plt, folder, t, runs))
        written.append(_profile(plt, folder, t, runs))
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


def _profile(plt, folder: Path, t: Table, runs: list[Run]) -> Path:
    """Performance profiles (rliable): the fraction of (dataset, seed) runs scoring above τ, per
    reward, with its 95% stratified-bootstrap band."""
    from rliable import library as rly

    cells = verdicts.cell_scores(runs, (t.learner, t.k, t.steps))
    top = max(max(v) for v in cells.values())
    taus = np.linspace(min(0.0, min(min(v) for v in cells.values())), max(top, 1.0), 101)
    fig, ax = plt.subplots(figsize=(4.8, 3.4))
    for m in [m for m in METHODS if any(r == m for _, r in cells)]:
        _, x = verdicts.score_matrices(cells, (m,))
        point, ci = verdicts.seeded_intervals(x[m], lambda s: rly.score_distributions(s, taus))
        ax.plot(taus, point, label=f"{NAMES[m]} ({x[m].size} runs)")
        ax.fill_between(taus, ci[0], ci[1], alpha=0.2)
    ax.set_xlabel("normalized score τ" if not t.learner.startswith("drqv2") else "success rate τ")
    ax.set_ylabel("fraction of runs with score > τ")
    title = f"{t.learner}, K = {t.k}, {budget(t.steps)} steps: performance profile"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    return _save(plt, fig, folder / f"{t.name}_profile.png")


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110,
                                                       metadata={"Software": None}))  # fmt: skip
    finally:
        plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results", help="folder searched for summary.json files")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    args = p.parse_args(argv)
    out = Path(args.out)
    if not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    for sub in ("tables", "figures"):
        if (out / sub).exists() and not (out / sub).is_dir():
            raise UsageError(f"{out / sub} is a file: results.py writes a folder there; move it")
    runs, excluded = load_runs(out)
    for path, why, _ in excluded:
        print(f"results.py: left out {out / path}: {why}", file=sys.stderr)
    if not runs:
        raise UsageError(f"no finished summary.json under {out} ({len(excluded)} left out)")
    all_tables = tables(runs, excluded, load_paper())
    written = write_tables(out, all_tables, excluded)
    references = load_references(out)
    written += write_progress(out, all_tables, runs, references)
    written += write_statistics(out, all_tables, runs, references)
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
