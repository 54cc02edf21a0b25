"""What results.py and verdicts.py both read: a run's record (Run), one table's (Table), and the
names they carry: a dataset id's row in the paper, its label and domain, a learner's experiment
and the paper's table beside it, a step budget, the rewards' display names and the number format.

results.py reads the runs into these records and writes the tables; verdicts.py decides the
paper's claims from them. Both import this module, which imports neither.
"""

from __future__ import annotations

from dataclasses import dataclass

from otirl_min import REWARDS

METHODS = REWARDS  # the paper's columns, in order
BOLD_POINTS = 5.0  # PAPER: bold marks the best; we bold within 5 points of it (works for any sign)
DOMAINS = {"hopper": "MuJoCo", "halfcheetah": "MuJoCo", "walker2d": "MuJoCo", "pen": "Adroit"}
DOMAINS |= {"door": "Adroit", "hammer": "Adroit", "relocate": "Adroit", "antmaze": "Antmaze"}
# MetaWorld task -> the paper's row name (Table 12 writes the v2 names, basketball v3).
METAWORLD = {t: f"{t}-v2" for t in ("window-open", "door-open", "door-lock", "push", "stick-push")}
METAWORLD |= {t: f"{t}-v2" for t in ("button-press-topdown", "hand-insert", "lever-pull")}
METAWORLD["basketball"] = "basketball-v3"
# A reward as the verdicts, the statistics and the online tables name it.
NAMES = {"oracle": "oracle", "ot": "OT", "temporalOT": "TemporalOT", "segMatch": "Seg-match"}
NAMES |= {"minDist": "Min-Dist", "segWindow": "Seg-window", "dense": "dense (MetaWorld's)"}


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
    if config.get("metric") == "euclidean" and "-euclidean" not in name:
        name += "-euclidean"  # (drqv2's algo names its metric already)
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


def num(v: float) -> str:
    """1 decimal, and two significant digits below 1 (Adroit's 0.03 must not print as 0.0)."""
    if v == 0 or abs(v) >= 1:
        return f"{v:.1f}"
    return f"{v:.2g}"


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
