"""How well each online labeler's episode return ranks a drqv2.py run's episodes by task progress,
in each cost space (the check that picks the cost space before any screening run).

    python label_check.py --run results/costs/stick-push-v3__drqv2-h256__segMatch__0

For every episode in the run's replay buffer (state mode): the labeled return of OT, TemporalOT,
Seg-match and Min-Dist against the run's demos (raw, before the first-episode scale, which is a
positive factor and ranks the same), MetaWorld's dense return of that episode (recorded by
drqv2.py in the checkpoint's progress) and the largest move from its start of each of the two
objects in the state (dims 4-6 and 11-13: e.g. stick-push's stick and thermos). Per labeler
and cost space, Spearman's rank correlation of the labeled return with each.
Cost spaces: the raw state under cosine (today's), and the states z-scored with the demos' mean
and std (online_data.StandardizedStates) under cosine and Euclidean distance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

import online_data
import otirl_min

LABELERS = otirl_min.REWARDS[1:]  # the IRL labelers
COST_SPACES = {  # name: (features of the states, given the demos' states; metric)
    "state, cosine": (lambda demos: online_data.state_features, "cosine"),
    "state-z, cosine": (online_data.StandardizedStates, "cosine"),
    "state-z, euclidean": (online_data.StandardizedStates, "euclidean"),
}
OBJECTS = (slice(4, 7), slice(11, 14))  # MetaWorld's two object positions in the 39-dim state


class CheckError(Exception):
    """A run folder this check cannot read: one line, exit code 2."""


def read_run(run: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """The run's config, its episodes' states (episodes, T + 1, 39) and dense returns."""
    try:
        ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
        replay = np.load(run / ckpt["replay"])
        states, n = replay["obs"], int(replay["n"])
    except (OSError, KeyError, RuntimeError, ValueError) as e:
        raise CheckError(f"{run} holds no readable drqv2.py checkpoint and replay ({e})") from e
    config, dense = ckpt["config"], np.array(ckpt["progress"].get("episode_dense_returns", []))
    if config.get("obs") != "state":
        raise CheckError(f"{run} is a pixel run: this check reads states from the replay")
    if len(dense) != ckpt["progress"]["episodes"]:
        raise CheckError(f"{run} records no dense return per episode (a run older than the check)")
    # The ring holds the last n episodes, the oldest in slot `next` once it has wrapped.
    order = (int(replay["next"]) + np.arange(n)) % n if len(dense) > n else np.arange(n)
    return config, states[order], dense[-n:]


def labeled_returns(states: np.ndarray, demos: list[dict], features, metric: str) -> dict:
    """labeler -> the raw labeled return of each episode (rewards of states 1..T, as drqv2)."""
    demo_feats = [features(d["states"]) for d in demos]
    out = {}
    for reward in LABELERS:
        out[reward] = np.array([
            otirl_min.online_episode_rewards(features(ep[1:]), demo_feats, reward, metric).sum()
            for ep in states
        ])  # fmt: skip
    return out


def object_moves(states: np.ndarray, dims: slice) -> np.ndarray:
    """An object's largest distance from its start, per episode (metres)."""
    obj = states[:, :, dims].astype(np.float64)
    return np.linalg.norm(obj - obj[:, :1], axis=-1).max(1)


def check(run: Path, demo_dir: str) -> dict:
    config, states, dense = read_run(run)
    args = argparse.Namespace(task=config["task"], n_demos=config["n_demos"], reward="segMatch",
                              demo_seed=config["demo_seed"], demo_dir=demo_dir,
                              cost_features="state")  # fmt: skip
    demos = online_data.labeler_demos(args)
    moves = [object_moves(states, dims) for dims in OBJECTS]
    rho = lambda a, b: float(spearmanr(a, b).statistic) if np.ptp(b) > 0 else None  # noqa: E731
    rows = []
    for space, (make, metric) in COST_SPACES.items():
        returns = labeled_returns(states, demos, make([d["states"] for d in demos]), metric)
        for reward, r in returns.items():
            rows.append({"cost space": space, "labeler": reward, "spearman_dense": rho(r, dense),
                         "spearman_moves": [rho(r, m) for m in moves]})  # fmt: skip
    spread = lambda x: [float(x.min()), float(np.median(x)), float(x.max())]  # noqa: E731
    return {"run": str(run), "task": config["task"], "episodes": len(states),
            "dense_return": spread(dense), "object_moves_m": [spread(m) for m in moves],
            "rows": rows}  # fmt: skip


def markdown(result: dict) -> str:
    shown = lambda v: "n/a" if v is None else f"{v:+.2f}"  # noqa: E731  (a constant: no rank)
    spread = lambda x, f: " / ".join(format(v, f) for v in x)  # noqa: E731
    moves = ", ".join(spread(m, ".3f") for m in result["object_moves_m"])
    lines = [f"{result['task']}: {result['episodes']} episodes of `{result['run']}`; dense "
             f"return {spread(result['dense_return'], '.1f')}, the objects' largest moves "
             f"{moves} m (min / median / max)", "",
             "| cost space | labeler | Spearman with the dense return | with object 1's move | "
             "with object 2's move |", "|---|---|---|---|---|"]  # fmt: skip
    for r in result["rows"]:
        m1, m2 = r["spearman_moves"]
        lines.append(f"| {r['cost space']} | {r['labeler']} | {shown(r['spearman_dense'])} | "
                     f"{shown(m1)} | {shown(m2)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def check_output(path: Path) -> None:
    """--json's file can be written: its folder exists and it is not a folder itself."""
    if path.is_dir():
        raise CheckError(f"--json {path} is a folder; give a file, e.g. {path / 'check.json'}")
    if not path.parent.is_dir():
        what = "is a file" if path.parent.exists() else "does not exist"
        raise CheckError(f"--json {path}: its folder {path.parent} {what}; create the folder or "
                         "give another --json")  # fmt: skip


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", nargs="+", required=True, help="drqv2.py run folders (state mode)")
    p.add_argument("--demo-dir", default="data/demos", help="the runs' demo cache")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)
    if args.json:  # checked before the work: the results would be lost at the end
        check_output(Path(args.json))
    found = [check(Path(run), args.demo_dir) for run in args.run]
    for result in found:
        print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(found, indent=2))
    return found


if __name__ == "__main__":
    try:
        main()
    except CheckError as e:
        print(f"label_check.py: error: {e}", file=sys.stderr)
        sys.exit(2)
