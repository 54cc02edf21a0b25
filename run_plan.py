"""run_all.sh's planner: every job line checked before anything runs, then run, resume or skip.

    python run_plan.py < candidates.txt > jobs.txt      # run_all.sh does this

Reads job lines as run_all.sh writes them (`python <learner>.py --flag value ...`). For each line it
builds the learner's Args from the flags and resolves them as the learner itself would (presets
filled, every value checked), then looks at each run folder the line writes:
- finished with the configuration asked for: skipped;
- started (checkpoint.pt) with that configuration: resumed (`--resume` added);
- holding a run of other settings: named in one line and left out, neither reused nor overwritten;
- empty: run.
"The configuration" is the resolved Args less the fields that change no result, compared by the
rule --resume uses (bookkeeping.changed_settings, with the learner's UNCHECKED). A bad value
anywhere (an unknown dataset, task, reward or flag, a value out of range) is one line on stderr
and exit code 2, and no line is printed: nothing starts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import shlex
import sys
from pathlib import Path

import bookkeeping as bk

LEARNERS = ("iql", "iql_stacked", "rebrac", "drqv2")


class PlanError(Exception):
    """A job line that cannot run: one line, exit code 2."""


def parse_flags(module, tokens: list[str]):
    """`--name value`, `--switch`, `--seeds 0 1 2` -> the learner's Args (run_all's flags only)."""
    fields = {f.name: f for f in dataclasses.fields(module.Args)}
    defaults = module.Args()
    values, i = {}, 0
    while i < len(tokens):
        name = tokens[i].removeprefix("--").replace("-", "_")
        if not tokens[i].startswith("--") or name not in fields:
            raise PlanError(f"{module.__name__}.py has no flag {tokens[i]}")
        default = getattr(defaults, name)
        if isinstance(default, bool):
            values[name], i = True, i + 1
            continue
        end = i + 1
        while end < len(tokens) and not tokens[end].startswith("--"):
            end += 1
        if end == i + 1:
            raise PlanError(f"{tokens[i]} needs a value")
        raw = tokens[i + 1 : end]
        values[name] = tuple(int(v) for v in raw) if name == "seeds" else convert(raw[0], default)
        i = end
    return dataclasses.replace(defaults, **values)


def convert(raw: str, default):
    if isinstance(default, str):
        return raw
    for kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            pass
    if default is None:
        return raw
    raise PlanError(f"not a number: {raw}")


def resolve(module, args):
    """The learner's own resolve (presets, checks); its notes go to stderr, not the job list."""
    if args.reward not in module.REWARDS:
        choose = ", ".join(module.REWARDS)
        raise PlanError(f"unknown reward {args.reward!r} for {module.__name__}.py; choose {choose}")
    try:
        with contextlib.redirect_stdout(sys.stderr):
            return module.resolve(args)
    except bk.UsageError as e:
        raise PlanError(str(e)) from e


def run_folder(module, args) -> Path:
    target = getattr(args, "env", None) or args.task
    return bk.run_folder(args.out, target, module.algo_name(args), args.reward, args.seed)


def folder_state(module, args, folder: Path) -> str:
    """ "new", "started", "finished" or a one-line reason why the folder must not be used."""
    summary = folder / "summary.json"
    started = (folder / "checkpoint.pt").exists() or (folder / "checkpoint.prev.pt").exists()
    if not summary.exists():
        return "started" if started else "new"
    try:
        s = json.loads(summary.read_text())
        recorded, done = s["config"], s["steps"] >= s["total_steps"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"{summary} is unreadable ({type(e).__name__}); move it away to rerun this run"
    defaults = resolve(module, dataclasses.replace(module.Args(), **_ids(args)))
    asked, unchecked = bk.config_of(args), module.UNCHECKED | {"seed", "seeds"}
    diff = bk.changed_settings(recorded, asked, unchecked, bk.config_of(defaults))
    if diff:
        shown = ", ".join(f"{k} {a} (recorded) vs {b}" for k, (a, b) in list(diff.items())[:3])
        why = f"{folder} holds a run of other settings ({shown})"
        return f"{why}: left alone (another --out, or --overwrite)"
    return "finished" if done else ("started" if started else "new")


def _ids(args) -> dict:
    """What names a run (its dataset or task, reward, seed): the rest of Args at its defaults."""
    keys = ("env", "task", "reward", "seed", "out")
    return {k: getattr(args, k) for k in keys if hasattr(args, k)}


def with_seeds(tokens: list[str], seeds: list[int]) -> list[str]:
    """A stacked `iql_stacked.py --seeds a b c` line's tokens with only `seeds` left."""
    i = tokens.index("--seeds")
    end = next((j for j in range(i + 1, len(tokens)) if tokens[j].startswith("--")), len(tokens))
    return tokens[: i + 1] + [str(s) for s in seeds] + tokens[end:]


def plan(line: str, modules: dict, overwrite: bool = False) -> tuple[list[str], list[str], int]:
    """One job line -> (the lines to run, the notes to print, the runs of other settings left
    alone). A stacked line runs its unfinished seeds only: the started ones resumed together,
    the new ones together; with `overwrite`, folders of other settings are replaced."""
    try:  # run_all.sh refuses newlines in its values; a line split by one still ends here
        tokens = shlex.split(line)
    except ValueError as e:
        raise PlanError(f"cannot read the job line {line!r} ({e})") from e
    if len(tokens) < 2:
        raise PlanError(f"not a job line (python <learner>.py --flag value ...): {line!r}")
    script = Path(tokens[1]).stem
    if script not in LEARNERS:
        raise PlanError(f"not a learner: {tokens[1]}")
    if script not in modules:
        modules[script] = importlib.import_module(script)
    module = modules[script]
    args = parse_flags(module, tokens[2:])
    seeds = getattr(args, "seeds", None) or (args.seed,)  # iql_stacked.py --seeds: a folder each
    groups, notes, left = {"started": [], "new": [], "other": []}, [], 0
    for seed in seeds:
        one = resolve(module, dataclasses.replace(args, seed=seed, resume=False))
        folder = run_folder(module, one)
        state = folder_state(module, one, folder)
        if state == "finished":
            notes.append(f"skip (finished): {folder}")
        elif state in ("new", "started"):
            groups[state].append(seed)
        elif overwrite:
            notes.append(f"overwrite: {state.split(' holds')[0]}")
            groups["other"].append(seed)
        else:
            notes.append(state)
            left += 1
    lines = []
    for state, flag in (("started", ["--resume"]), ("new", []), ("other", ["--overwrite"])):
        if groups[state]:
            kept = with_seeds(tokens, groups[state]) if "--seeds" in tokens else tokens
            lines.append(shlex.join(kept + flag))
    return lines, notes, left


def main(argv: list[str]) -> int:
    """Exit status 0, 2 (a bad line: nothing is printed) or 3 (runs of other settings were left
    alone: the rest is planned, and run_all.sh says so and exits non-zero at the end)."""
    modules, out, errors, notes, left = {}, [], [], [], 0
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        try:
            kept, said, n = plan(line, modules, overwrite="--overwrite" in argv)
        except PlanError as e:
            errors.append(str(e))
            continue
        notes, out, left = notes + said, out + kept, left + n
    for note in notes:
        print(note, file=sys.stderr)
    for error in dict.fromkeys(errors):  # once each, not once per seed
        print(f"run_all.sh: error: {error}", file=sys.stderr)
    if errors:
        return 2
    print("\n".join(out) + ("\n" if out else ""), end="")
    return 3 if left else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
