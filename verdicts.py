"""The statistics behind the paper's five claims and the rules that decide them, read by results.py.

The rules are docs/results.md's "Verdict rules" (fixed before the runs they judge), here as code:

- Statistics: a run is one (dataset, seed) avg4 score of a table (one learner, K and step budget);
  per reward the mean and the IQM over its runs, P(X > OT), P(X > oracle) and the differences of
  means, each with a 95% stratified-bootstrap interval (rliable, Agarwal et al. 2021: seeds are
  resampled within each dataset; REPS replications from RandomState(CI_SEED), so a rerun gives the
  same bytes). That is the BOOTSTRAP reading, the rule's. SEED_LEVEL is a second opinion, never
  the rule: a seed's mean over the datasets is one value, with 95% (Welch) t intervals.
- Verdicts (claim_1 ... claim_5): *reproduces*, *does not reproduce* or *cannot tell*, from where
  an interval lies against MARGIN (the tables' bold rule: 5 normalized points, success-rate points
  online) or against chance; a claim of several parts reproduces when every part does and does
  not when any part does not.
  A table with fewer than MIN_SEEDS seeds in a cell gets *cannot tell* on every claim. Online,
  claim 5 is read task by task (claim_groups): each task's grid was picked by its own screening.
- Notes under each verdict, none of them the rule: the verdict with each dataset left out (what
  it hinges on), the seed-level reading and, for a table of one dataset, the paper's numbers on
  it; claim 5 is also read on progress (the dense return's scale), not the paper's measure.

It takes results.py's records (records.Run, records.Table) and returns Statistics, verdicts,
their markdown and the verdict matrix (claim × learner: each verdict, the interval that decides
it, what it hinges on); results.py writes the files (tables/statistics.md, tables/verdicts.md,
the matrix in tables/headline.md).
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from otirl_min import REWARDS
from records import BOLD_POINTS, METHODS, NAMES, Run, Table, budget, num, paper_row, row_label

# ----- statistics: rliable's stratified bootstrap, and the verdicts it gives -----
# Agarwal et al. (2021), rliable: a run is one (dataset, seed) score; the bootstrap resamples the
# seeds within each dataset (stratified), 95% percentile intervals. Every interval draws from its
# own RandomState(CI_SEED), so a rerun writes the same bytes and adding a reward moves no other's.
REPS = 2000  # bootstrap replications (rliable's own default for its performance profiles)
CI_SEED = 0
# Equivalence margin of "competitive" and "near the oracle", in normalized points (success-rate
# points online): the tables' bold rule (BOLD_POINTS), 5% of the 0-100 scale the paper reports,
# about the seed-to-seed std of an IQL score on D4RL's MuJoCo sets in the paper's tables.
MARGIN = BOLD_POINTS
MIN_SEEDS = 3  # fewer seeds per cell: every verdict is "cannot tell" (1 seed: a point interval)
LABELERS = REWARDS[1:]  # the IRL labelers


def cell_scores(runs: list[Run], table: tuple) -> dict[tuple[str, str], list[float]]:
    """(dataset, reward) -> the table's avg4 scores, in seed order."""
    cells = defaultdict(list)
    for r in sorted(runs, key=lambda r: r.seed):
        if r.table == table:
            cells[(r.env, r.reward)].append(r.score)
    return cells


def score_matrices(cells: dict, rewards: tuple) -> tuple[list[str], dict[str, np.ndarray]]:
    """reward -> (seeds, datasets) scores over the datasets that every one of `rewards` has, the
    first n seeds of each cell (n: the fewest any of those cells has); none if a reward has none."""
    envs = sorted({e for e, _ in cells if all((e, r) in cells for r in rewards)})
    if not envs:
        return [], {}
    n = min(len(cells[(e, r)]) for e in envs for r in rewards)
    matrix = lambda r: np.array([[cells[(e, r)][i] for e in envs] for i in range(n)])  # noqa: E731
    return envs, {r: matrix(r) for r in rewards}


@dataclass(frozen=True)
class Estimate:
    point: float
    low: float  # the 95% interval
    high: float

    def __str__(self) -> str:
        return f"{num(self.point)} [{num(self.low)}, {num(self.high)}]"


def estimate(scores, func) -> Estimate:
    """rliable's point estimate and 95% stratified-bootstrap interval of func(scores); a tuple of
    matrices is resampled independently (two rewards' runs are not paired)."""
    point, ci = seeded_intervals(scores, func)
    return Estimate(float(np.ravel(point)[0]), *map(float, np.ravel(ci)))


def seeded_intervals(scores, func) -> tuple[np.ndarray, np.ndarray]:
    """rliable.library.get_interval_estimates of one entry, from RandomState(CI_SEED). rliable's
    independent (two-sample) bootstrap draws from NumPy's global RNG, so that is seeded too for
    the call and restored after; arch's warning that random_state is deprecated is silenced."""
    import warnings

    from rliable import library as rly  # imports seaborn and arch: only when statistics are made

    saved = np.random.get_state()  # noqa: NPY002
    np.random.seed(CI_SEED)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = rly.get_interval_estimates(
                {"x": scores}, func, reps=REPS, random_state=np.random.RandomState(CI_SEED)
            )
    finally:
        np.random.set_state(saved)  # noqa: NPY002
    return point["x"], ci["x"]


def aggregate_mean(x: np.ndarray) -> np.ndarray:
    return np.array([np.mean(x)])


def aggregate_iqm(x: np.ndarray) -> np.ndarray:
    """The interquartile mean of all runs (rliable's metrics.aggregate_iqm)."""
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(x)])


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of runs x (n, datasets) and y (m, datasets): per dataset the share of (x, y) pairs
    with x > y, ties counting half (the Mann-Whitney U / nm of rliable's
    metrics.probability_of_improvement, tested equal), averaged over the datasets. Vectorized:
    rliable's scipy call per dataset made results.py 40 s slower on the 88 committed runs."""
    greater = (x[:, None, :] > y[None, :, :]).mean((0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean((0, 1))
    return np.array([np.mean(greater + 0.5 * ties)])


def mean_difference(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.array([np.mean(x) - np.mean(y)])


def per_seed_means(x: np.ndarray) -> np.ndarray:
    """(seeds, datasets) scores -> each seed's mean over the datasets."""
    return x.mean(axis=1)


def t_interval(x: np.ndarray) -> Estimate:
    """The mean of per-seed means and its 95% one-sample t interval (a point for no spread)."""
    from scipy import stats

    m = per_seed_means(x)
    if len(m) < 2 or np.ptp(m) == 0:
        return Estimate(float(m.mean()), float(m.mean()), float(m.mean()))
    ci = stats.ttest_1samp(m, 0.0).confidence_interval(0.95)
    return Estimate(float(m.mean()), float(ci.low), float(ci.high))


def welch(x: np.ndarray, y: np.ndarray) -> Estimate:
    """mean(X) - mean(Y) of per-seed means and its 95% Welch t interval (a point for no spread)."""
    from scipy import stats

    a, b = per_seed_means(x), per_seed_means(y)
    d = float(a.mean() - b.mean())
    if min(len(a), len(b)) < 2 or np.ptp(a) == np.ptp(b) == 0:
        return Estimate(d, d, d)
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    return Estimate(d, float(ci.low), float(ci.high))


@dataclass(frozen=True)
class Reading:
    """How the intervals that the claims' rules read are made. BOOTSTRAP is the rule's: rliable's
    stratified bootstrap over (dataset, seed) runs, "X beats Y" as P(X > Y) against 0.5.
    SEED_LEVEL is a second opinion, not the rule: a seed's mean over the datasets is one value,
    95% t intervals (Welch's for two rewards), "X beats Y" as mean(X) - mean(Y) against 0."""

    name: str
    mean: object  # (seeds, datasets) -> Estimate
    improvement: object  # x, y -> Estimate
    difference: object  # x, y -> Estimate
    chance: float  # the improvement at which X and Y are even
    beats: str  # how the improvement reads, of {x} and {y}


BOOTSTRAP = Reading(
    "bootstrap",
    lambda x: estimate(x, aggregate_mean),
    lambda x, y: estimate((x, y), probability_of_improvement),
    lambda x, y: estimate((x, y), mean_difference),
    0.5,
    "P({x} > {y})",
)
SEED_LEVEL = Reading("seed level", t_interval, welch, welch, 0.0, "mean({x}) − mean({y})")


@dataclass
class Statistics:
    """One table's aggregates: per reward over all its (dataset, seed) runs, and per dataset."""

    table: Table
    envs: dict[str, list[str]]  # reward -> the datasets its mean and IQM are over
    runs: dict[str, int]  # reward -> its (dataset, seed) runs in them
    seeds: dict[str, int]  # reward -> the seeds per dataset used (the fewest any cell has)
    mean: dict[str, Estimate]
    iqm: dict[str, Estimate]
    improvement: dict[tuple[str, str], Estimate]  # (X, Y) -> P(X > Y) (the reading's)
    difference: dict[tuple[str, str], Estimate]  # (X, Y) -> mean(X) - mean(Y), all datasets
    per_dataset: dict[tuple[str, str, str], Estimate]  # (env, X, Y) -> mean(X) - mean(Y)
    reading: Reading = BOOTSTRAP


def statistics(t: Table, runs: list[Run], reading: Reading = BOOTSTRAP, full: bool = True):
    """The table's Statistics; full: with the IQM and the per-dataset differences (the bootstrap's
    tables), else only what the claims read."""
    cells = cell_scores(runs, (t.learner, t.k, t.steps))
    present = [m for m in METHODS if any(r == m for _, r in cells)]
    st = Statistics(t, {}, {}, {}, {}, {}, {}, {}, {}, reading)
    for m in present:
        envs, x = score_matrices(cells, (m,))
        st.envs[m], st.runs[m], st.seeds[m] = envs, x[m].size, x[m].shape[0]
        st.mean[m] = reading.mean(x[m])
        if full:
            st.iqm[m] = estimate(x[m], aggregate_iqm)
    for base in ("ot", "oracle"):
        for m in present:
            if m == base or base not in present or m not in LABELERS:
                continue
            envs, x = score_matrices(cells, (m, base))
            if not envs:
                continue
            st.improvement[(m, base)] = reading.improvement(x[m], x[base])
            st.difference[(m, base)] = reading.difference(x[m], x[base])
            for i, env in enumerate(envs if full else ()):
                pair = (x[m][:, i : i + 1], x[base][:, i : i + 1])
                st.per_dataset[(env, m, base)] = estimate(pair, mean_difference)
    for m in LABELERS:  # claim 1: Seg-match against every other labeler
        if m != "segMatch" and {m, "segMatch"} <= set(present):
            envs, x = score_matrices(cells, ("segMatch", m))
            if envs:
                st.difference[("segMatch", m)] = reading.difference(x["segMatch"], x[m])
    return st


def k_differences(k1: Table, kn: Table, runs: list[Run], reading: Reading = BOOTSTRAP):
    """reward -> mean(K = n) - mean(K = 1) over the datasets run at both K (Fig. 4's claim)."""
    one, many = (cell_scores(runs, (t.learner, t.k, t.steps)) for t in (k1, kn))
    out = {}
    for m in LABELERS:
        envs = sorted({e for e, r in many if r == m and (e, m) in one})
        if envs:
            n = min(min(len(one[(e, m)]), len(many[(e, m)])) for e in envs)
            x = np.array([[many[(e, m)][i] for e in envs] for i in range(n)])
            y = np.array([[one[(e, m)][i] for e in envs] for i in range(n)])
            out[m] = reading.difference(x, y)
    return out


# ----- the paper's five claims, decided by rules fixed before their runs (docs/results.md) -----
REPRODUCES, DOES_NOT, CANNOT_TELL = "reproduces", "does not reproduce", "cannot tell"


def above(e: Estimate, bound: float) -> bool:
    return e.low > bound


def below(e: Estimate, bound: float) -> bool:
    return e.high < bound


def all_of(parts: list[str]) -> str:
    """A claim made of parts: reproduces if every part does, does not if any part does not."""
    if DOES_NOT in parts:
        return DOES_NOT
    return REPRODUCES if parts and all(p == REPRODUCES for p in parts) else CANNOT_TELL


def decide(good: bool, bad: bool) -> str:
    return REPRODUCES if good else DOES_NOT if bad else CANNOT_TELL


@dataclass(frozen=True)
class Part:
    """One part of a claim's rule: its verdict, the interval it read (as shown), and by how much
    that interval clears the bound of the rule (negative where it does not)."""

    verdict: str
    shown: str
    clearance: float


def lies_above(e: Estimate, bound: float, shown: str) -> Part:
    return Part(decide(above(e, bound), below(e, bound)), f"{shown} {e}", e.low - bound)


def lies_below(e: Estimate, bound: float, shown: str) -> Part:
    return Part(decide(below(e, bound), above(e, bound)), f"{shown} {e}", bound - e.high)


def lies_within(e: Estimate, margin: float, shown: str) -> Part:
    inside, outside = above(e, -margin) and below(e, margin), below(e, -margin) or above(e, margin)
    return Part(decide(inside, outside), f"{shown} {e}", min(e.low + margin, margin - e.high))


class Found(NamedTuple):
    """A claim decided: the verdict, every interval it read, and the part(s) that decide it."""

    verdict: str
    shown: str
    deciding: str


def found_of(parts: list[Part], shown: str) -> Found:
    """The claim's verdict (all_of its parts) and what decides it: the parts that fail it, else
    the parts that cannot tell, else the part whose interval clears its bound by the least."""
    verdict = all_of([p.verdict for p in parts])
    for v in (DOES_NOT, CANNOT_TELL):
        if hit := [p.shown for p in parts if p.verdict == v]:
            return Found(verdict, shown, "; ".join(hit))
    return Found(verdict, shown, min(parts, key=lambda p: p.clearance).shown)


def beats(st: Statistics, x: str, y: str) -> str:
    return st.reading.beats.format(x=x, y=y)


def claim_1(st: Statistics) -> Found | None:
    """Seg-match is the best or competitive: for every other labeler Y, the interval of
    mean(Seg-match) - mean(Y) lies above -MARGIN; does not if one lies below -MARGIN."""
    diffs = {y: st.difference.get(("segMatch", y)) for y in LABELERS if y != "segMatch"}
    if None in diffs.values():
        return None
    parts = [lies_above(e, -MARGIN, f"Seg-match − {NAMES[y]}") for y, e in diffs.items()]
    shown = ", ".join(f"− {NAMES[y]} {e}" for y, e in diffs.items())
    return found_of(parts, f"mean(Seg-match) {shown}")


def claim_2(st: Statistics) -> Found | None:
    """Min-Dist does well offline: the interval of P(Min-Dist > OT) lies above 0.5 (below: not);
    the seed-level reading: mean(Min-Dist) - mean(OT) above 0."""
    e, even = st.improvement.get(("minDist", "ot")), st.reading.chance
    if e is None:
        return None
    part = lies_above(e, even, beats(st, "Min-Dist", "OT"))
    return found_of([part], part.shown)


def claim_3(st: Statistics) -> Found | None:
    """IRL rewards come near the oracle: for every labeler X, the interval of mean(X) - mean(oracle)
    lies above -MARGIN; does not if one lies below -MARGIN."""
    diffs = {x: st.difference.get((x, "oracle")) for x in LABELERS}
    if None in diffs.values():
        return None
    parts = [lies_above(e, -MARGIN, f"{NAMES[x]} − oracle") for x, e in diffs.items()]
    shown = ", ".join(f"{NAMES[x]} {e}" for x, e in diffs.items())
    return found_of(parts, f"mean(X) − mean(oracle): {shown}")


def claim_4(diffs: dict[str, Estimate]) -> Found | None:
    """Temporal alignment holds up with K while OT and Min-Dist decline: the intervals of
    mean(K) - mean(K = 1) lie above -MARGIN for Seg-match and TemporalOT and below 0 for OT and
    Min-Dist; does not if one of the first lies below -MARGIN or one of the second above 0."""
    if set(diffs) != set(LABELERS):
        return None
    change = "K − (K = 1)"
    parts = [lies_above(diffs[m], -MARGIN, f"{NAMES[m]} {change}") for m in ("segMatch",
             "temporalOT")] + [lies_below(diffs[m], 0, f"{NAMES[m]} {change}") for m in ("ot",
             "minDist")]  # fmt: skip
    shown = ", ".join(f"{NAMES[m]} {diffs[m]}" for m in LABELERS)
    return found_of(parts, f"mean(K) − mean(K = 1): {shown}")


def claim_5(st: Statistics) -> Found | None:
    """Online, Seg-match ≈ TemporalOT ≫ OT and Min-Dist fails: P(Seg-match > OT) above 0.5
    (below: not); mean(Seg-match) - mean(TemporalOT) inside ±MARGIN (wholly outside: not); the
    mean success of Min-Dist below MARGIN (above: not)."""
    p, d = st.improvement.get(("segMatch", "ot")), st.difference.get(("segMatch", "temporalOT"))
    fail = st.mean.get("minDist")
    if None in (p, d, fail):
        return None
    parts = [lies_above(p, st.reading.chance, beats(st, "Seg-match", "OT")),
             lies_within(d, MARGIN, "mean(Seg-match) − mean(TemporalOT)"),
             lies_below(fail, MARGIN, "Min-Dist's mean")]  # fmt: skip
    return found_of(parts, "; ".join(part.shown for part in parts))


CLAIMS = {
    1: "Seg-match is the best or competitive overall (Table 2, Fig. 1)",
    2: "Min-Dist does well offline, above OT (Table 2)",
    3: "IRL rewards come near the oracle (Table 2)",
    4: "temporal alignment holds up with K while OT and Min-Dist decline (Fig. 4)",
    5: "online, Seg-match ≈ TemporalOT ≫ OT and Min-Dist fails (Table 12)",
}


def claims_of(t: Table, st: Statistics, all_tables: list[Table], runs: list[Run]) -> list:
    """[(claim, Found or None)] of one K = 1 table: claims 1-3 offline, 4 where the
    same learner and budget ran at K > 1, 5 online."""
    if t.learner.startswith("drqv2"):
        return [(5, claim_5(st))]
    found = [(1, claim_1(st)), (2, claim_2(st)), (3, claim_3(st))]
    for kn in (u for u in all_tables if (u.learner, u.steps) == (t.learner, t.steps)):
        if kn.k != 1:
            found.append((4, claim_4(k_differences(t, kn, runs, st.reading))))
    return found


def decided(t: Table, all_tables: list[Table], runs: list[Run], reading: Reading) -> dict:
    """claim -> Found of the table's runs under a reading (the claims' rules, with the table's
    rule on too few seeds, as for the verdict itself)."""
    st = statistics(t, runs, reading, full=False)
    found = {c: v for c, v in claims_of(t, st, all_tables, runs) if v is not None}
    if few := too_few_seeds(st):
        found = {c: short_of_seeds(v, few) for c, v in found.items()}
    return found


def left_out_each(t: Table, all_tables: list[Table], runs: list[Run], envs: list[str]) -> dict:
    """claim -> [(dataset, verdict with that dataset left out)], the rule's reading, for a table
    of two or more datasets."""
    out = defaultdict(list)
    for env in envs if len(envs) > 1 else ():
        kept = [r for r in runs if r.env != env]
        for c, found in decided(t, all_tables, kept, BOOTSTRAP).items():
            out[c].append((env, found.verdict))
    return out


def paper_numbers(t: Table, env: str) -> str | None:
    """The paper's own scores of the row a one-dataset table ran on (what its claims compare)."""
    row = next((r for r in t.rows if r["env"] == env), None)
    shown = [f"{NAMES[m]} {num(row[f'{m}_paper'])}" for m in METHODS
             if row is not None and row.get(f"{m}_paper") is not None]  # fmt: skip
    if not shown:
        return None
    source = ", ".join(f"Table {n}" for n in t.paper_tables)
    unit = "env steps" if t.learner.startswith("drqv2") else "updates"
    return f"the paper's {paper_row(env)} row ({source}, 1M {unit}): {', '.join(shown)}"


def too_few_seeds(st: Statistics) -> str:
    """The note of a table with fewer than MIN_SEEDS seeds in a cell ("" if none is short)."""
    short = ", ".join(f"{NAMES[m]} {n}" for m, n in st.seeds.items() if n < MIN_SEEDS)
    return f" (seeds per cell: {short}; fewer than {MIN_SEEDS})" if short else ""


def short_of_seeds(found: Found, few: str) -> Found:
    """The table's rule on too few seeds: cannot tell, decided by the seeds, not an interval."""
    return Found(CANNOT_TELL, found.shown + few, few.strip(" ()"))


@dataclass(frozen=True)
class Verdict:
    """One claim's verdict for one table, with what decides it and what it hinges on."""

    claim: int
    verdict: str
    shown: str  # every interval the rule read
    deciding: str  # the interval(s) that decide it (found_of)
    hinge: str  # the leave-one-out's reading: the datasets it hinges on, or why there is none
    notes: list[str]  # the lines under it in verdicts.md


def hinge_of(verdict: str, left_out: list[tuple[str, str]], n_envs: int) -> str:
    if n_envs == 1:
        return "one dataset"
    if not left_out:
        return "no leave-one-out (a dataset short of runs)"
    flips = [row_label(e) for e, v in left_out if v != verdict]
    return f"it hinges on {', '.join(flips)}" if flips else "no single dataset"


def claim_groups(t: Table, runs: list[Run]) -> list[tuple[str, list[Run]]]:
    """(heading, runs) per verdict of a table: an offline table's runs together (the rule pools its
    datasets), an online table's task by task. Each online grid ran on the task its own screening
    picked; pooled with a task where no run learned (stick-push-v3's grid, every success 0), its
    differences and Min-Dist's mean would be halved, which eases claim 5's ≈ and "fails" parts."""
    heading = f"{t.learner}, {budget(t.steps)} steps"
    if not t.learner.startswith("drqv2"):
        return [(heading, runs)]
    key = (t.learner, t.k, t.steps)
    tasks = sorted({r.env for r in runs if r.table == key})
    return [(f"{heading}, {env}", [r for r in runs if r.table != key or r.env == env])
            for env in tasks]  # fmt: skip


def verdicts(all_tables: list[Table], all_stats: dict[str, Statistics], runs: list[Run]) -> list:
    """(heading, [Verdict]) per learner and budget (online: per task too, claim_groups); the
    notes: the verdict with each dataset left out, the seed-level second opinion and, for a table
    of one dataset, the paper's numbers on it."""
    out = []
    groups = [(t, h, rs) for t in all_tables if t.k == 1 for h, rs in claim_groups(t, runs)]
    for t, heading, group in groups:
        st = all_stats[t.name] if group is runs else statistics(t, group, full=False)
        rows = [(c, v) for c, v in claims_of(t, st, all_tables, group) if v is not None]
        if rows and (few := too_few_seeds(st)):  # the table's rule: one short reward, all wait
            rows = [(c, short_of_seeds(v, few)) for c, v in rows]
        if not rows:
            continue
        # the datasets that every reward ran on (a row still running its rewards is no evidence)
        envs = sorted(set.intersection(*(set(es) for es in st.envs.values())))
        dropped = left_out_each(t, all_tables, group, envs)
        seed_level = decided(t, all_tables, group, SEED_LEVEL)
        paper = paper_numbers(t, envs[0]) if len(envs) == 1 else None
        noted = []
        for c, found in rows:
            notes = []
            hinge = hinge_of(found.verdict, dropped.get(c, []), len(envs))
            if dropped.get(c):
                each = ", ".join(f"{row_label(e)} *{v}*" for e, v in dropped[c])
                notes.append(f"each dataset left out: {each}; {hinge}")
            if c in seed_level:
                v, seen, _ = seed_level[c]
                notes.append(f"seed level (Welch t intervals of per-seed means; a second opinion, "
                             f"not the rule): *{v}*; {seen}")  # fmt: skip
            if paper is not None:
                notes.append(f"on one dataset only: {paper}")
            noted.append(Verdict(c, found.verdict, found.shown, found.deciding, hinge, notes))
        out.append((heading, noted))
    return out


def progress_verdicts(all_tables: list[Table], runs: list[Run], progress_avg4) -> list:
    """Claim 5's second reading, not the paper's measure: its rule applied to progress avg4 (the
    mean progress of the last four evaluations, 0 random to 100 the expert), margin MARGIN
    progress points; [(heading, Found)] per online table and task (claim_groups) with progress
    for every run.
    progress_avg4: run -> that value or None (results.progress_avg4 on the run's dense-return
    scale)."""
    out = []
    online = [t for t in all_tables if t.k == 1 and t.learner.startswith("drqv2")]
    groups = [(t, h, rs) for t in online for h, rs in claim_groups(t, runs)]
    for t, heading, group in groups:
        table_runs = [r for r in group if r.table == (t.learner, t.k, t.steps)]
        scored = [(r, progress_avg4(r)) for r in table_runs]
        if not scored or any(p is None for _, p in scored):
            continue
        st = statistics(t, [dataclasses.replace(r, score=p) for r, p in scored], full=False)
        if (found := claim_5(st)) is None:
            continue
        if few := too_few_seeds(st):  # the table's rule, as for success
            found = short_of_seeds(found, few)
        out.append((heading, found))
    return out


def verdicts_markdown(found: list, on_progress: list = ()) -> str:
    lines = ["# The paper's claims, decided by the rules of docs/results.md (results.py)", "",
             f"95% stratified-bootstrap intervals (rliable, {REPS} replications, seed "
             f"{CI_SEED}) over each table's (dataset, seed) runs; margin {MARGIN:g} normalized "
             "points. Under each verdict: the verdict with each dataset left out, and a "
             "seed-level second opinion (95% Welch t intervals of the per-seed means over the "
             "datasets; P(X > Y) read as mean(X) − mean(Y) against 0), neither of which is the "
             "rule."]  # fmt: skip
    for heading, rows in found:
        lines += ["", f"## {heading}", ""]
        for v in rows:
            lines.append(f"- Claim {v.claim} ({heading}), {CLAIMS[v.claim]}: *{v.verdict}*; "
                         f"{v.shown}.")  # fmt: skip
            lines += [f"  - {note}." for note in v.notes]
    if on_progress:
        lines += ["", "## Claim 5 on progress (not the paper's measure)", "",
                  "The same rule on progress avg4 (0: a uniform-random policy, 100: the scripted "
                  f"expert), margin {MARGIN:g} progress points.", ""]  # fmt: skip
        lines += [f"- Claim 5 on progress ({heading}): *{f.verdict}*; {f.shown}."
                  for heading, f in on_progress]  # fmt: skip
    return "\n".join(lines) + "\n"


SHORT_CLAIMS = {
    1: "1. Seg-match best or competitive",
    2: "2. Min-Dist above OT offline",
    3: "3. IRL rewards near the oracle",
    4: "4. Seg-match, TemporalOT hold up with K; OT, Min-Dist decline",
    5: "5. online, Seg-match ≈ TemporalOT ≫ OT; Min-Dist fails",
}


def verdict_matrix_markdown(found: list, on_progress: list = ()) -> str:
    """One table, claim × learner and budget: each cell the verdict, the interval(s) that decide
    it (the one that fails it, or cannot tell, or clears its bound by the least) and what it
    hinges on; "—" where the table's runs do not test the claim."""
    heads = sorted((h for h, _ in found), key=lambda h: h.startswith("drqv2"))  # offline first
    cells = {(v.claim, h): f"*{v.verdict}*: {v.deciding}; {v.hinge}" for h, rows in found
             for v in rows}  # fmt: skip
    lines = ["| claim | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for c, name in SHORT_CLAIMS.items():
        if any((c, h) in cells for h in heads):
            lines.append(f"| {name} | " + " | ".join(cells.get((c, h), "—") for h in heads) + " |")
    if on_progress:
        by = {h: f"*{f.verdict}*: {f.deciding}" for h, f in on_progress}
        row = " | ".join(by.get(h, "—") for h in heads)
        lines.append(f"| 5 on progress (0 random, 100 expert; not the paper's measure) | {row} |")
    return "\n".join(lines) + "\n"


def statistics_markdown(st: Statistics) -> str:
    t = st.table
    lines = [f"## {t.learner}, K = {t.k}, {budget(t.steps)} steps", "",
             "| reward | datasets | runs | mean [95% CI] | IQM [95% CI] | P(X > OT) | "
             "P(X > oracle) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in st.mean:
        p_ot, p_or = st.improvement.get((m, "ot")), st.improvement.get((m, "oracle"))
        lines.append(f"| {NAMES.get(m, m)} | {len(st.envs[m])} | {st.runs[m]} | {st.mean[m]} | "
                     f"{st.iqm[m]} | {p_ot or ''} | {p_or or ''} |")  # fmt: skip
    tasks = sorted(set().union(*st.envs.values()))
    if t.learner.startswith("drqv2") and len(tasks) > 1:  # rliable pools tasks; claim 5 does not
        pooled = f"These aggregates pool {len(tasks)} tasks ({', '.join(tasks)}), each from its own"
        lines += ["", pooled + " grid or screening; claim 5 reads each task alone (verdicts.md)."]
    pairs = sorted({(x, y) for _, x, y in st.per_dataset}, key=lambda p: (p[1] != "ot", p))
    if pairs:
        lines += ["", "Per dataset, mean(X) − mean(Y) over seeds [95% CI]:", ""]
        heads = " | ".join(f"{NAMES[x]} − {NAMES[y]}" for x, y in pairs)
        lines.append(f"| dataset | {heads} |")
        lines.append("|---|" + "---|" * len(pairs))
        for env in sorted({e for e, _, _ in st.per_dataset}):
            cells = [str(st.per_dataset.get((env, x, y), "")) for x, y in pairs]
            lines.append(f"| {row_label(env)} | " + " | ".join(cells) + " |")
        widths = [e.high - e.low for e in st.per_dataset.values()]
        n = min(st.seeds.values())
        lines += ["", f"Median width of these intervals: {num(float(np.median(widths)))} points, "
                  f"from {n} seed(s) per cell. A cell of n seeds has only C(2n − 1, n) distinct "
                  f"bootstrap resamples ({math.comb(2 * n - 1, n)} here), so with few seeds "
                  "these intervals are narrower than a true 95% one (they under-cover): they "
                  "describe the seeds that ran, they are not a test."]  # fmt: skip
    return "\n".join(lines) + "\n"
