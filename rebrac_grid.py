"""The tuning grid of ReBRAC's App. A.3 (Dong, Omori & Ross 2025): every (actor_bc, critic_bc) pair
of the dataset's domain grid x --grid-seeds seeds, each a rebrac.py run with the tuned preset
(App. A.3's batch, γ and learning rates); then the avg4 table grid.md / grid.csv, the chosen pair.

A driver around rebrac.py, not part of the algorithm: it takes rebrac.py's flags and writes under
<out>/grid__<env>__rebrac-tuned__<reward>/actor<a>_critic<c>/ one ordinary rebrac.py run folder
per pair and seed. Runs finished with the same settings are skipped, unfinished ones resumed; a
run recorded with other settings refuses the whole grid in one line before anything trains.

Example: python rebrac_grid.py --env hopper-medium-v2 --reward ot --grid-seeds 3 --steps 300000
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import tyro

import bookkeeping as bk
import offline_data
from rebrac import UNCHECKED, Args, algo_name, main, resolve


@dataclasses.dataclass
class GridArgs(Args):
    """rebrac.py's flags (each grid run's, less the pair it sets) and the grid's own."""

    grid_seeds: int = 1  # seeds 0..N-1 per (actor_bc, critic_bc) pair


def run_args(args: GridArgs) -> Args:
    """One grid run's rebrac.py flags: the grid's own flags are not a run's."""
    return Args(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Args)})


def run_dir(args: Args) -> Path:
    return bk.run_folder(args.out, args.env, algo_name(args), args.reward, args.seed)


# PAPER: App. A.3's grids (actor_bc x critic_bc) per domain.
GRIDS = {
    "mujoco": ([0.001, 0.01, 0.05, 0.1, 0.5], [0, 0.001, 0.01, 0.1, 0.5]),
    "adroit": ([0.001, 0.05, 0.01, 0.1], [0, 0.001, 0.01, 0.1, 0.5]),
    "antmaze": ([0.001, 0.002, 0.01, 0.02, 0.1, 0.2], [0, 0.001, 0.01, 0.1]),
}


def grid(args: GridArgs) -> dict:
    """Every (actor_bc, critic_bc) pair of the domain's grid x --grid-seeds seeds, with the tuned
    preset (App. A.3's batch, γ and learning rates); runs finished with these settings are
    skipped, unfinished ones resumed, and a run of other settings under --out refuses the whole
    grid before anything trains. Writes grid.csv and grid.md (avg4 mean ± std per pair); returns
    the chosen pair."""
    bk.check_flags(args, {"grid_seeds": bk.AT_LEAST_1})
    seeds, args = args.grid_seeds, run_args(dataclasses.replace(args, preset="tuned"))
    base = resolve(dataclasses.replace(args, actor_bc=0.0, critic_bc=0.0))  # check the flags first
    actors, critics = GRIDS[offline_data.dataset_info(args.env).domain]
    root = Path(args.out) / f"grid__{args.env}__{algo_name(args)}__{args.reward}"
    pairs = [(a, c) for a in actors for c in critics]
    runs = {(a, c, s): grid_pair(root, args, a, c, s) for a, c in pairs for s in range(seeds)}
    for one in runs.values():
        check_grid_run(one)
    rows = []
    for a, c in pairs:
        scores = [grid_run(runs[(a, c, s)]) for s in range(seeds)]
        mean, std = float(np.mean(scores)), float(np.std(scores))
        rows.append(dict(actor_bc=a, critic_bc=c, avg4_mean=mean, avg4_std=std))
    best = max(rows, key=lambda r: r["avg4_mean"])
    write_grid_tables(root, rows, best, base, seeds)
    return best


def grid_pair(root: Path, args: Args, actor_bc: float, critic_bc: float, seed: int) -> Args:
    """The resolved settings of one grid run, resumed if it has a checkpoint (a folder without
    one holds no training to keep: it is started afresh)."""
    pair = dataclasses.replace(args, actor_bc=actor_bc, critic_bc=critic_bc, seed=seed)
    out = root / f"actor{actor_bc:g}_critic{critic_bc:g}"
    resume = (run_dir(dataclasses.replace(pair, out=str(out))) / bk.CHECKPOINT).exists()
    return resolve(dataclasses.replace(pair, out=str(out), resume=resume, overwrite=not resume))


def check_grid_run(args: Args) -> None:
    """Refuse (one line) a grid run recorded with other settings: it is neither reused nor
    overwritten, so a rerun with another --batch-size, --gamma, --steps, ... needs another --out."""
    path = run_dir(args) / bk.SUMMARY
    try:
        config = json.loads(path.read_text())["config"]
    except FileNotFoundError:
        return
    except (ValueError, KeyError, TypeError) as e:
        raise bk.UsageError(f"{path} is unreadable ({e}); delete it") from e
    diff = bk.changed_settings(config, bk.config_of(args), UNCHECKED)
    if diff:
        raise bk.UsageError(
            f"{run_dir(args)} holds a grid run of other settings (recorded, asked: {diff}); it "
            "is neither reused nor overwritten: pass another --out"
        )


def grid_run(args: Args) -> float:
    """avg4 of one grid run (its settings already checked): read from its finished summary, or
    trained (resumed if started)."""
    done = run_dir(args) / bk.SUMMARY
    finished = json.loads(done.read_text()) if done.exists() else {}
    if finished.get("steps") == args.steps:
        return finished["normalized_score_avg4"]
    return main(args)["normalized_score_avg4"]


def write_grid_tables(root: Path, rows: list, best: dict, args: Args, seeds: int) -> None:
    root.mkdir(parents=True, exist_ok=True)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    bk.atomic_write(root / "grid.csv", lambda tmp: tmp.write_text(text.getvalue()))
    title = f"# {args.env} {args.reward}: avg4 over {seeds} seed(s), {args.steps} steps"
    title += f", batch {args.batch_size}, γ {args.gamma:g}, lr {args.actor_lr:g}/{args.critic_lr:g}"
    lines = [title, "", "| actor_bc | critic_bc | avg4 |", "|---|---|---|"]
    for r in rows:
        cell = f"{r['avg4_mean']:.1f} ± {r['avg4_std']:.1f}" + (" (chosen)" if r is best else "")
        lines.append(f"| {r['actor_bc']:g} | {r['critic_bc']:g} | {cell} |")
    bk.atomic_write(root / "grid.md", lambda tmp: tmp.write_text("\n".join(lines) + "\n"))
    print(f"rebrac_grid.py: grid table in {root / 'grid.md'}; chosen {best}")


def cli() -> None:
    with bk.one_line_errors("rebrac_grid.py"):
        best = grid(tyro.cli(GridArgs))
    print(json.dumps(best))


if __name__ == "__main__":
    cli()
