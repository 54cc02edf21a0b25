"""results.py: which runs make a cell, totals over the same rows, bold for any sign, bad summaries
left out by name, names outside the paper, and the tables rebuilt byte for byte."""

from __future__ import annotations

import builtins
import csv
import errno
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import records
import results
import verdicts

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def fewer_bootstrap_replications(monkeypatch):
    """200 replications keep these tests at seconds; the committed tables use verdicts.REPS."""
    monkeypatch.setattr(verdicts, "REPS", 200)


def fixture_summary(folder: Path, algo, env, reward, seed, scores, k=1, **config):
    """A finished run's summary.json, as the learners write it (scores at every 1000 steps)."""
    d = folder / f"{env}__{algo}__{reward}__{seed}"
    d.mkdir(parents=True)
    hist = [{"step": 1000 * (i + 1), "normalized_score": s} for i, s in enumerate(scores)]
    steps = 1000 * len(scores)
    s = {
        "algo": algo,
        "env": env,
        "reward": reward,
        "seed": seed,
        "steps": steps,
        "total_steps": steps,
        "normalized_scores": hist,
        "normalized_score_avg4": sum(scores[-4:]) / len(scores[-4:]),
        "config": {"n_experts": k, "metric": "cosine", "steps": steps, "gamma": 0.99}
        | {"seed": seed, "env": env, "reward": reward, "out": str(folder)}
        | config,
    }
    (d / "summary.json").write_text(json.dumps(s))
    return d


def table_row(table: str, label: str) -> list[str]:
    line = next(x for x in table.splitlines() if x.startswith(f"| {label} |"))
    return [c.strip() for c in line.split("|")[2:-1]]


@pytest.mark.slow
def test_cells_totals_and_figures(tmp_path):
    out = tmp_path / "r"
    for seed, (a, b) in enumerate([(50, 70), (60, 80)]):
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "segMatch", seed, [a] * 4)
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "ot", seed, [b] * 4)
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "oracle", seed, [90] * 4)
        fixture_summary(out / "K5", "iql", "hopper-medium-replay-v2", "ot", seed, [b - 10] * 4, k=5)
    fixture_summary(out, "iql", "antmaze-umaze-v2", "minDist", 0, [10, 20, 30, 40, 50])
    written = results.main(["--out", str(out)])
    table = (out / "tables" / "iql_4k.md").read_text()
    cells = table_row(table, "hopper-medium-replay")
    assert cells[0:2] == ["90.0 ± 0.0 (2)", "94.66"]  # oracle: ours (seeds) | the paper's Table 2
    assert cells[2:4] == ["**75.0 ± 5.0 (2)**", "65.59"]  # OT, the row's best: bold
    assert cells[6:8] == ["55.0 ± 5.0 (2)", "87.69"]  # Seg-match, 20 points below: not bold
    assert "population std" in table and "within 5 normalized points" in table
    # a single seed has no spread; avg4 is the mean of the last four
    assert table_row((out / "tables" / "iql_5k.md").read_text(), "antmaze-umaze-play")[8] == (
        "**35.0 ± n/a (1)**"
    )
    with open(out / "tables" / "iql_4k.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["row"] == "hopper-medium-replay" and float(rows[0]["ot_mean"]) == 75.0
    assert rows[0]["ot_std"] == "5.000" and rows[0]["ot_seeds"] == "2"
    total = next(r for r in rows if r["row"].startswith("MuJoCo total"))
    assert float(total["ot_mean"]) == 75.0 and float(total["ot_paper"]) == 65.59  # CSV totals: ours
    k5 = (out / "tables" / "iql_K5_4k.md").read_text()
    assert "no paper numbers for K = 5" in k5 and "65.59" not in k5  # not Table 2's K = 1 numbers
    for name in ("iql_4k_aggregate.png", "iql_4k_curves.png", "iql_4k_versus_K.png"):
        path = out / "figures" / name
        assert path in written and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_cell_holds_one_configuration_one_run_per_seed(tmp_path, capsys):
    out = tmp_path / "r"
    env = "hopper-medium-replay-v2"
    for seed, score in enumerate([98, 10, 40]):  # a grid's pairs: never seeds of the Table 6 cell
        grid = out / f"grid__{env}__rebrac-tuned__ot" / f"pair{seed}"
        fixture_summary(grid, "rebrac-tuned", env, "ot", 0, [score] * 4)
    fixture_summary(out, "rebrac-tuned", env, "ot", 0, [60] * 4)
    fixture_summary(out, "rebrac-tuned", env, "ot", 1, [70] * 4)
    fixture_summary(out / "copy", "rebrac-tuned", env, "ot", 1, [70] * 4)  # a copied folder
    fixture_summary(out / "other", "rebrac-tuned", env, "ot", 2, [5] * 4, gamma=0.5)
    fixture_summary(out / "quick", "rebrac-tuned", env, "ot", 0, [1] * 5)  # another budget
    results.main(["--out", str(out), "--no-figures"])
    table = (out / "tables" / "rebrac-tuned_4k.md").read_text()
    assert table_row(table, "hopper-medium-replay")[2] == "**65.0 ± 5.0 (2)**"
    assert "Excluded: 5 run(s)" in table
    assert "1 other settings than the cell's 2 run(s)" in table and "1 seed 1 twice" in table
    excluded = (out / "tables" / "excluded.md").read_text()
    assert "gamma 0.5 vs 0.99" in excluded and excluded.count("rebrac_grid.py run") == 3
    assert table_row((out / "tables" / "rebrac-tuned_5k.md").read_text(), "hopper-medium-replay")[
        2
    ].startswith("**1.0 ± n/a (1)")
    assert capsys.readouterr().err.count("results.py: left out") == 5


def test_totals_add_the_same_rows_on_both_sides(tmp_path):
    out = tmp_path / "r"
    for reward, score in [("oracle", 90), ("ot", 60), ("segMatch", 70)]:
        fixture_summary(out, "iql", "hopper-medium-replay-v2", reward, 0, [score] * 4)
    fixture_summary(out, "iql", "walker2d-medium-v2", "ot", 0, [50] * 4)  # OT only: not a full row
    results.main(["--out", str(out), "--no-figures"])
    total = table_row((out / "tables" / "iql_4k.md").read_text(), "MuJoCo total, 1 of 9 rows")
    assert total[0:6] == ["90.0", "94.66", "60.0", "65.59", "", ""]  # not 110.0 beside 249.20
    assert total[6:8] == ["70.0", "87.69"]


def test_bold_works_on_negative_rows(tmp_path):
    out = tmp_path / "r"
    for reward, score in [("ot", -5.0), ("segMatch", -8.0), ("minDist", -20.0), ("oracle", -1)]:
        fixture_summary(out, "iql", "door-human-v1", reward, 0, [score] * 4)
    results.main(["--out", str(out), "--no-figures"])
    cells = table_row((out / "tables" / "iql_4k.md").read_text(), "door-human")
    assert cells[2].startswith("**-5.0") and cells[6].startswith("**-8.0")
    assert cells[8].startswith("-20.0") and cells[0].startswith("-1.0")  # oracle is never bold


def test_bad_summaries_are_named_and_left_out(tmp_path, capsys):
    out = tmp_path / "r"
    fixture_summary(out, "iql", "hopper-medium-v2", "ot", 0, [30.0] * 4)
    nan = fixture_summary(out, "iql", "hopper-medium-v2", "ot", 1, [1.0] * 4) / "summary.json"
    nan.write_text(
        nan.read_text().replace('"normalized_score_avg4": 1.0', '"normalized_score_avg4": NaN')
    )
    cut = fixture_summary(out, "iql", "hopper-medium-v2", "ot", 2, [1.0] * 4) / "summary.json"
    cut.write_text(cut.read_text()[:50])
    half = fixture_summary(out, "iql", "hopper-medium-v2", "ot", 3, [1.0] * 4) / "summary.json"
    half.write_text(half.read_text().replace('"steps": 4000,', '"steps": 2000,', 1))
    only_k = fixture_summary(out / "K5", "rebrac", "hopper-medium-v2", "ot", 0, [1.0] * 4, k=5)
    assert only_k.exists()  # an algo with K > 1 runs only: no crash
    results.main(["--out", str(out)])
    table = (out / "tables" / "iql_4k.md").read_text()
    assert (
        table_row(table, "hopper-medium")[2] == "**30.0 ± n/a (1)**" and "nan" not in table.lower()
    )
    err = capsys.readouterr().err
    assert f"left out {cut.parent}: unreadable summary.json (JSONDecodeError" in err
    assert "no finite score within ±10000 (avg4 = nan)" in err
    assert "unfinished (2000 of 4000 steps)" in err
    assert (out / "tables" / "rebrac_K5_4k.md").exists()


def test_summaries_of_the_wrong_types_or_ranges_are_left_out_by_name(tmp_path, capsys):
    out = tmp_path / "r"
    fixture_summary(out, "iql", "hopper-medium-v2", "ot", 0, [30.0] * 4)
    avg = '"normalized_score_avg4": 1.0'
    odd = {
        1: ('"steps": 4000,', '"steps": "x",'),
        2: (avg, '"normalized_score_avg4": 1.7e308'),
        3: (avg, '"normalized_score_avg4": true'),
        4: ('"normalized_score": 1.0}', '"normalized_score": 1.7e308}'),
    }
    for seed, (old, new) in odd.items():
        path = fixture_summary(out, "iql", "hopper-medium-v2", "ot", seed, [1.0] * 4)
        path = path / "summary.json"
        path.write_text(path.read_text().replace(old, new, 1))
    results.main(["--out", str(out)])  # tables and figures: no TypeError, no OverflowError
    table = (out / "tables" / "iql_4k.md").read_text()
    assert table_row(table, "hopper-medium")[2] == "**30.0 ± n/a (1)**"  # seed 0 alone
    err = capsys.readouterr().err
    assert "steps is 'x', not an integer >= 0" in err and "(avg4 = True)" in err
    assert "(avg4 = 1.7e+308)" in err and "normalized_scores holds an entry" in err
    (out / "tables").rename(out / "t")
    (out / "tables").write_text("a user's file")
    with pytest.raises(results.UsageError, match="tables is a file: results.py writes a folder"):
        results.main(["--out", str(out)])


def test_names_from_summaries_are_checked_before_they_name_a_file(tmp_path, capsys):
    """An algo, env, reward, K or budget that is no name (a path, '|', '_', a huge number) leaves
    its run out by name: every table and figure stays inside --out/tables and --out/figures."""
    out = tmp_path / "r"
    fixture_summary(out, "iql", "hopper-medium-v2", "ot", 0, [30.0] * 4)
    odd = {
        1: ("algo", "../../x"),
        2: ("algo", str(tmp_path / "abs")),
        3: ("algo", "iql_K5"),  # would be the file of iql at K = 5
        4: ("algo", "IQL"),  # iql's files on a case-insensitive file system
        5: ("env", "../hopper-medium-v2"),
        6: ("env", "hopper|medium-v2"),
        7: ("reward", "ot|x"),
        8: ("reward", "../y"),
        9: ("n_experts", 10**200),
        10: ("total_steps", 10**200),
    }
    for seed, (key, value) in odd.items():
        path = fixture_summary(out, "iql", "hopper-medium-v2", "ot", seed, [1.0] * 4)
        s = json.loads((path / "summary.json").read_text())
        if key == "n_experts":
            s["config"][key] = value
        else:
            s[key] = value
            s["steps"] = value if key == "total_steps" else s["steps"]
        (path / "summary.json").write_text(json.dumps(s))
    results.main(["--out", str(out)])
    outside = [p for p in tmp_path.rglob("*") if p != out and not p.is_relative_to(out)]
    assert outside == []
    made = {p.parent.name for p in out.rglob("*") if p.is_file() and p.name != "summary.json"}
    assert made == {"tables", "figures"}
    assert {p.name.split("_")[0] for p in (out / "figures").iterdir()} == {"iql"}
    table = (out / "tables" / "iql_4k.md").read_text()
    assert table_row(table, "hopper-medium")[2] == "**30.0 ± n/a (1)**"  # seed 0 alone
    err = capsys.readouterr().err
    for seed, (key, _) in odd.items():
        head = f"left out {out / f'hopper-medium-v2__iql__ot__{seed}'}: "
        line = next(x for x in err.splitlines() if x.startswith(f"results.py: {head}"))
        kind = "a name results.py does not write"
        kind = "unreadable summary.json" if key in ("n_experts", "total_steps") else kind
        assert line.split(head)[1].startswith(f"{kind} (") and f"{key} is " in line
    assert "algo is '../../x', not lowercase letters, digits, '.' and '-'" in err
    assert "reward is 'ot|x', not one of oracle, ot, temporalOT, segMatch, minDist, segW" in err
    assert "env is 'hopper|medium-v2', not a dataset or task id" in err
    assert "total_steps is beyond 1e+12" in err and "config n_experts is 1000000000" in err


def test_a_summary_that_is_no_regular_file_is_left_out_and_blocks_nothing(tmp_path, capsys):
    """A FIFO named summary.json blocked results.py forever (a read waits for a writer): a FIFO,
    a device or a folder is left out by name."""
    out = tmp_path / "r"
    fixture_summary(out, "iql", "hopper-medium-v2", "ot", 0, [30.0] * 4)
    fifo, device, folder = (out / f"hopper-medium-v2__iql__ot__{seed}" for seed in (1, 2, 3))
    for d in (fifo, device, folder):
        d.mkdir()
    os.mkfifo(fifo / "summary.json")
    (device / "summary.json").symlink_to(os.devnull)
    (folder / "summary.json").mkdir()

    def blocked(*_):
        pytest.fail("results.py blocked reading a FIFO")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(60)
    try:
        results.main(["--out", str(out), "--no-figures"])
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    table = (out / "tables" / "iql_4k.md").read_text()
    assert table_row(table, "hopper-medium")[2] == "**30.0 ± n/a (1)**"
    err = capsys.readouterr().err
    why = "unreadable summary.json (ValueError: {}, not a regular file)"
    assert f"left out {fifo}: " + why.format("a FIFO") in err
    assert f"left out {device}: " + why.format("a character device") in err
    assert f"left out {folder}: " + why.format("a folder") in err


def read_only(monkeypatch, root: Path) -> None:
    """Writes under root fail as on a read-only mount (EROFS): opening for writing, making a
    folder (an existing one: EEXIST first, as Linux checks), renaming, unlinking (even a missing
    file). Reading is left alone."""

    def under(path) -> bool:
        return isinstance(path, str | os.PathLike) and Path(path).resolve().is_relative_to(root)

    def refuse(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    real_open = io.open

    def fake_open(file, mode="r", *args, **kwargs):
        if set(mode) & set("wax+") and under(file):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def fake_mkdir(path, *args, real=os.mkdir, **kwargs):
        if under(path) and not os.path.exists(path):
            refuse(path)
        return real(path, *args, **kwargs)

    def deny(real):
        def fake(*paths, **kwargs):
            for path in paths:
                if under(path):
                    refuse(path)
            return real(*paths, **kwargs)

        return fake

    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)
    for name in ("replace", "rename", "unlink"):
        monkeypatch.setattr(os, name, deny(getattr(os, name)))


@pytest.mark.slow
@pytest.mark.parametrize("where", ["fresh", "rerun", "figures"])
def test_a_read_only_file_system_is_one_line_naming_the_path(tmp_path, monkeypatch, where):
    """--out on a read-only file system (a fresh folder, one with tables already, or figures/ read-
    only alone): a UsageError naming the path and "read-only" (exit 2), not an OSError."""
    out = tmp_path / "r"
    for seed in range(2):
        fixture_summary(out, "iql", "hopper-medium-v2", "ot", seed, [10.0 + seed] * 4)
    if where != "fresh":
        results.main(["--out", str(out)])
    sub = "figures" if where == "figures" else "tables"
    root = (out / "figures" if where == "figures" else out).resolve()
    read_only(monkeypatch, root)
    with pytest.raises(results.UsageError) as e:
        results.main(["--out", str(out)])
    message = str(e.value)
    assert "\n" not in message and "its file system is read-only" in message
    assert message.startswith(f"cannot write {out / sub}")
    assert not [p for p in out.rglob("*.tmp")]


def test_names_outside_the_paper_get_their_own_rows_and_columns(tmp_path):
    out = tmp_path / "r"
    fixture_summary(out, "iql", "hopper-medium-replay-local", "ot", 0, [40] * 4)
    fixture_summary(out, "iql", "hopper-medium-replay-local", "segWindow", 0, [45] * 4)
    fixture_summary(out, "iql", "hopper-expert-local", "ot", 0, [0.034] * 4)
    fixture_summary(out, "drqv2", "door-open-v3", "ot", 0, [20] * 4, obs="state")
    results.main(["--out", str(out), "--no-figures"])
    table = (out / "tables" / "iql_4k.md").read_text()
    assert "| dataset | oracle | paper | ot | paper |" in table and "| segWindow | paper |" in table
    assert table_row(table, "hopper-medium-replay (local data)")[2:4] == [
        "**40.0 ± n/a (1)**",
        "65.59",
    ]
    assert "D4RL's number for the nearest dataset, not the same experiment" in table
    assert table_row(table, "hopper-expert (local data)")[2:4] == ["**0.034 ± n/a (1)**", ""]
    total = table_row(table, "MuJoCo total (local data), 1 of 9 rows")
    assert total[2:4] == ["40.0", "65.59"] and total[-2:] == ["", ""]  # segWindow: no total
    state = (out / "tables" / "drqv2_4k.md").read_text()  # states: not Table 12's experiment
    assert "drqv2's numbers: the paper ran another setting" in state
    assert records.learner({"algo": "drqv2", "obs": "pixels", "config": {}}) == "drqv2-pixels"
    assert records.paper_setting("drqv2-pixels-resnet") and not records.paper_setting("iql-bf16")
    assert records.paper_algo("td3bc-tuned") == "td3bc" and not records.paper_setting("td3bc-tuned")


def test_tables_rebuild_byte_for_byte_and_usage_errors(tmp_path):
    out = tmp_path / "r"
    for seed in range(2):
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "ot", seed, [10.0 + seed] * 4)
    results.main(["--out", str(out)])
    first = {p.name: p.read_bytes() for p in (out / "tables").iterdir()}
    first |= {p.name: p.read_bytes() for p in (out / "figures").iterdir()}
    results.main(["--out", str(out)])
    again = {p.name: p.read_bytes() for p in (out / "tables").iterdir()}
    again |= {p.name: p.read_bytes() for p in (out / "figures").iterdir()}
    assert first == again
    res = subprocess.run(
        [sys.executable, str(ROOT / "results.py"), "--out", str(tmp_path / "none")],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2 and res.stderr.startswith("results.py: error: --out")
    assert "Traceback" not in res.stderr


def test_a_drqv2_algo_that_names_its_metric_is_not_tagged_twice():
    s = {"algo": "drqv2-z-euclidean-h256", "config": {"metric": "euclidean", "obs": "state"}}
    assert records.learner(s) == "drqv2-z-euclidean-h256"
    assert records.learner({"algo": "iql", "config": {"metric": "euclidean"}}) == "iql-euclidean"


def test_a_field_added_later_at_its_old_value_is_the_same_configuration(tmp_path):
    """drqv2's --metric came after the door-open runs: a new cosine run joins their cell."""
    out = tmp_path / "r"
    fixture_summary(out, "drqv2", "door-open-v3", "ot", 0, [10.0] * 4)  # recorded without metric
    (out / "door-open-v3__drqv2__ot__0" / "summary.json").write_text(
        (out / "door-open-v3__drqv2__ot__0" / "summary.json").read_text().replace(
            '"metric": "cosine", ', ""))  # fmt: skip
    fixture_summary(out, "drqv2", "door-open-v3", "ot", 1, [20.0] * 4)  # metric cosine
    results.main(["--out", str(out), "--no-figures"])
    assert "15.0 ± 5.0 (2)" in (out / "tables" / "drqv2_4k.md").read_text()


def online_fixture(folder: Path, reward, seed, success, dense, env="stick-push-v3"):
    """A finished drqv2 run with per-evaluation success rates and dense returns."""
    d = fixture_summary(folder, "drqv2-h256", env, reward, seed, success, obs="state")
    s = json.loads((d / "summary.json").read_text())
    s["success_rate_avg4"] = s.pop("normalized_score_avg4")
    s["evaluations"] = [
        {"step": h["step"], "success_rate": h["normalized_score"]}
        | ({} if dense is None else {"dense_return": dense[i]})
        for i, h in enumerate(s["normalized_scores"])
    ]
    (d / "summary.json").write_text(json.dumps(s))


def test_online_progress_reports_the_dense_return_by_hand(tmp_path):
    """tables/online_progress.md: first-4 / last-4 dense means, their change, the highest values
    with their step; a run recorded before the dense return is not listed."""
    out = tmp_path / "r"
    online_fixture(out, "ot", 0, [0.0] * 8, [1, 2, 3, 4, 5, 6, 7, 8])
    online_fixture(out, "ot", 1, [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0], [4] * 7 + [2])
    online_fixture(out, "segMatch", 0, [0.0] * 8, None)
    results.main(["--out", str(out), "--no-figures"])
    text = (out / "tables" / "online_progress.md").read_text()
    none = "— | — | —"  # no progress scale: no summary reference, no dense_references.json
    assert (
        f"| stick-push-v3 | OT | 0 | 8 | 0.00 | 0.00 | {none} | 2.50 | 6.50 | +160% | 8.00 (8000) |"
        in text
    )
    assert (
        f"| OT | 1 | 8 | 0.00 | 0.30 (3000) | {none} | 4.00 | 3.50 | -12% | 4.00 (1000) |" in text
    )
    # over seeds: success avg4 0 and 0 (0.3 is not in the last four), dense last 4 = 6.5 and
    # 3.5, change +160% and -12.5%
    assert "| stick-push-v3 | OT | 0.00 ± 0.00 (2) | — | 5.00 ± 1.50 (2) | +74% |" in text
    assert "Seg-match" not in text
    # the scale: 100 (dense - random) / (expert - random), random 1 and expert 9 (task's file)
    (out / "dense_references.json").write_text(
        json.dumps({"stick-push-v3": {"expert": 9.0, "random": 1.0, "episodes": 20}})
    )
    results.main(["--out", str(out), "--no-figures"])
    text = (out / "tables" / "online_progress.md").read_text()
    # seed 0: dense 1..8 -> progress 0, 12.5, ..., 87.5; first 4 18.75, last 4 68.75
    assert "| OT | 0 | 8 | 0.00 | 0.00 | 18.75 | 68.75 | 87.50 (8000) | 2.50 | 6.50 |" in text
    assert "| stick-push-v3 | OT | 0.00 ± 0.00 (2) | 50.00 ± 18.75 (2) | 5.00 ± 1.50 (2) |" in text
    # a run's own recorded progress wins over the file's scale
    run = out / "stick-push-v3__drqv2-h256__ot__1" / "summary.json"
    s = json.loads(run.read_text())
    s["evaluations"] = [e | {"progress": 1.0} for e in s["evaluations"]]
    run.write_text(json.dumps(s))
    results.main(["--out", str(out), "--no-figures"])
    text = (out / "tables" / "online_progress.md").read_text()
    assert "| OT | 1 | 8 | 0.00 | 0.30 (3000) | 1.00 | 1.00 | 1.00 (1000) | 4.00 |" in text
    (out / "dense_references.json").write_text(json.dumps({"stick-push-v3": {"expert": 0}}))
    with pytest.raises(results.UsageError, match="is not a table of dense references"):
        results.main(["--out", str(out), "--no-figures"])


def test_paper_rows_and_numbers():
    assert records.paper_row("hopper-medium-replay-local") == "hopper-medium-replay"
    assert records.paper_row("antmaze-umaze-v2") == "antmaze-umaze-play"
    assert records.paper_row("D4RL/pen/human-v2") == "pen-human"
    assert (
        records.paper_row("door-open-v3") == "door-open-v2"
        and records.domain("door-open-v2") == "Metaworld"
    )
    assert records.paper_row("basketball-v3") == "basketball-v3"
    paper = results.load_paper()
    assert paper[("iql", "hopper-medium-replay", "segMatch")][:2] == (87.69, 1.1)  # Table 2
    assert paper[("rebrac-tuned", "pen-human", "ot")][2] == "7"
    assert paper[("drqv2", "stick-push-v2", "temporalOT")][0] == 98.19  # Table 12
    assert paper[("td3bc", "MuJoCo-total", "oracle")][0] == 682.93  # Table 8
    assert records.budget(100_000) == "100k" and records.budget(1_000_000) == "1M"
    assert (
        records.num(0.3) == "0.3" and records.num(0.034) == "0.034" and records.num(12.34) == "12.3"
    )


# ----- statistics (rliable) and the verdicts -----
def test_bootstrap_on_a_hand_made_case():
    """One dataset, seeds [0, 10]: the resampled means are 0, 5 or 10 (1/4, 1/2, 1/4), so the
    95% percentile interval is [0, 10]; identical seeds give a point."""
    e = verdicts.estimate(np.array([[0.0], [10.0]]), verdicts.aggregate_mean)
    assert (e.point, e.low, e.high) == (5.0, 0.0, 10.0)
    e = verdicts.estimate(np.array([[3.0], [3.0], [3.0]]), verdicts.aggregate_iqm)
    assert (e.point, e.low, e.high) == (3.0, 3.0, 3.0)
    # the same inputs give the same interval, whatever ran before (seeded, global RNG restored)
    x = np.array([[1.0, 4.0], [2.0, 8.0], [6.0, 5.0]])
    first = verdicts.estimate((x, x[::-1] + 1), verdicts.mean_difference)
    np.random.seed(123)  # noqa: NPY002
    assert verdicts.estimate((x, x[::-1] + 1), verdicts.mean_difference) == first
    assert np.random.randint(1000) == np.random.RandomState(123).randint(1000)  # noqa: NPY002


def test_probability_of_improvement_is_rliables():
    from rliable import metrics

    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 4, (3, 5)).astype(float), rng.integers(0, 4, (4, 5)).astype(float)
    ours = verdicts.probability_of_improvement(x, y)[0]
    assert ours == pytest.approx(metrics.probability_of_improvement(x, y), abs=1e-12)
    assert verdicts.probability_of_improvement(x, x)[0] == 0.5  # identical score sets
    assert verdicts.estimate((x, x.copy()), verdicts.probability_of_improvement).point == 0.5
    assert verdicts.probability_of_improvement(x + 10, x)[0] == 1.0


def verdict_fixture(out: Path, segmatch_shift: float, oracle_seeds: int = 3) -> str:
    """Two datasets x 3 seeds (the oracle: oracle_seeds) x the five rewards; Seg-match's scores
    shifted by segmatch_shift."""
    base = {"oracle": 60, "ot": 50, "temporalOT": 52, "segMatch": 51, "minDist": 49}
    for env_i, env in enumerate(("hopper-medium-v2", "walker2d-medium-v2")):
        for reward, level in base.items():
            for seed in range(oracle_seeds if reward == "oracle" else 3):
                score = level + env_i + seed + (segmatch_shift if reward == "segMatch" else 0)
                fixture_summary(out, "iql", env, reward, seed, [score] * 4)
    return computed_verdicts(out)


def computed_verdicts(out: Path) -> str:
    """tables/verdicts.md's text as results.main makes it, without the statistics the verdicts do
    not read (IQM, per-dataset differences: two thirds of the bootstrap calls)."""
    runs, excluded = results.load_runs(out)
    all_tables = results.tables(runs, excluded, results.load_paper())
    all_stats = {t.name: verdicts.statistics(t, runs, full=False) for t in all_tables}
    return verdicts.verdicts_markdown(verdicts.verdicts(all_tables, all_stats, runs))


def claim_line(text: str, claim: int) -> str:
    return next(line for line in text.splitlines() if line.startswith(f"- Claim {claim} "))


def test_verdicts_flip_when_scores_move_past_the_margin(tmp_path):
    text = verdict_fixture(tmp_path / "a", 0.0)
    level = claim_line(text, 1)  # Seg-match within 1 of all
    assert "*reproduces*" in level
    far = verdict_fixture(tmp_path / "b", -verdicts.MARGIN - 4)  # 8 below TemporalOT
    assert "*does not reproduce*" in claim_line(far, 1)
    near = claim_line(verdict_fixture(tmp_path / "c", -verdicts.MARGIN + 1), 1)  # 5 below: the edge
    assert "*cannot tell*" in near
    assert "*does not reproduce*" in claim_line(text, 3)  # every labeler 8-11 below the oracle
    short = verdict_fixture(tmp_path / "d", 0.0, oracle_seeds=1)  # the table's rule: all wait
    for claim in (1, 2, 3):
        assert "*cannot tell*" in claim_line(short, claim)
        assert claim_line(short, claim).endswith("(seeds per cell: oracle 1; fewer than 3).")


def test_a_verdict_names_the_dataset_it_hinges_on(tmp_path):
    """Seg-match 10 below the other labelers on two datasets and 40 above on a third: pooled it is
    competitive (claim 1 reproduces); without the third it is not, and the note says so."""
    envs = ("hopper-medium-v2", "walker2d-medium-v2", "halfcheetah-medium-v2")
    for env in envs:
        for reward in ("oracle", "ot", "temporalOT", "segMatch", "minDist"):
            for seed in range(3):
                shift = (40 if env.startswith("halfcheetah") else -10) * (reward == "segMatch")
                fixture_summary(tmp_path, "iql", env, reward, seed, [50 + seed + shift] * 4)
    text = computed_verdicts(tmp_path)
    assert "*reproduces*" in claim_line(text, 1)
    lines = text.splitlines()
    note = lines[lines.index(claim_line(text, 1)) + 1]
    assert note == (
        "  - each dataset left out: halfcheetah-medium *does not reproduce*, hopper-medium "
        "*reproduces*, walker2d-medium *reproduces*; it hinges on halfcheetah-medium."
    )
    seed_level = lines[lines.index(claim_line(text, 1)) + 2]
    assert seed_level.startswith("  - seed level (Welch t intervals of per-seed means")
    two = claim_line(text, 2)  # Min-Dist = OT on every dataset: no dataset changes "cannot tell"
    assert "*cannot tell*" in two and "no single dataset." in lines[lines.index(two) + 1]


def test_seed_level_intervals_are_welchs_by_hand():
    """Per-seed means over the datasets, then Welch's t interval (unequal variances, Welch-
    Satterthwaite degrees of freedom), computed here from its formula."""
    from scipy import stats

    x = np.array([[1.0, 3.0], [4.0, 6.0], [2.0, 2.0]])  # per-seed means 2, 5, 2
    y = np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 2.0], [3.0, 1.0]])  # 0, 1, 1, 2
    a, b = np.array([2.0, 5.0, 2.0]), np.array([0.0, 1.0, 1.0, 2.0])
    va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 4
    df = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 3)
    half = stats.t.ppf(0.975, df) * np.sqrt(va + vb)
    e = verdicts.welch(x, y)
    assert e.point == pytest.approx(2.0)
    assert (e.low, e.high) == pytest.approx((2.0 - half, 2.0 + half))
    one = verdicts.t_interval(x)  # one sample: mean 3, sd sqrt(3), 2 degrees of freedom
    assert (one.low, one.high) == pytest.approx(3.0 + np.array([-1, 1]) * stats.t.ppf(0.975, 2))
    flat = verdicts.welch(np.ones((3, 1)), np.zeros((3, 1)))  # no spread: a point
    assert (flat.point, flat.low, flat.high) == (1.0, 1.0, 1.0)


def test_claim_5_is_read_task_by_task_online(tmp_path):
    """Two tasks in one online table: on door-open, Seg-match 58 against TemporalOT 50 (8 apart,
    outside ±M: does not reproduce); stick-push, where nothing learned, all 0. Pooled, the
    difference would be 4 (inside ±M) and the claim would reproduce; read per task it does not."""
    level = {"ot": 20.0, "temporalOT": 50.0, "segMatch": 58.0, "minDist": 2.0}
    for reward, v in level.items():
        for seed in range(3):
            online_fixture(tmp_path, reward, seed, [v + 0.5 * seed] * 4, None, "door-open-v3")
            online_fixture(tmp_path, reward, seed, [0.0] * 4, None)
    results.main(["--out", str(tmp_path), "--no-figures"])
    text = (tmp_path / "tables" / "verdicts.md").read_text()
    claims = [x for x in text.splitlines() if x.startswith("- Claim 5 ")]
    assert len(claims) == 2
    assert claims[0].startswith("- Claim 5 (drqv2-h256, 4k steps, door-open-v3), online")
    assert "*does not reproduce*" in claims[0] and "TemporalOT) 8.0 [" in claims[0]
    assert claims[1].startswith("- Claim 5 (drqv2-h256, 4k steps, stick-push-v3), online")
    assert "*cannot tell*; P(Seg-match > OT) 0.5 [0.5, 0.5]" in claims[1]
    matrix = (tmp_path / "tables" / "headline.md").read_text()
    assert "| drqv2-h256, 4k steps, door-open-v3 | drqv2-h256, 4k steps, stick-push-v3 |" in matrix
    pooled = (tmp_path / "tables" / "statistics.md").read_text()  # rliable's aggregates do pool
    assert "These aggregates pool 2 tasks (door-open-v3, stick-push-v3)" in pooled


def test_claim_5_has_a_second_reading_on_progress(tmp_path):
    """Every success 0 (claim 5 cannot tell); on progress, Seg-match 50 ≈ TemporalOT 50 ≫ OT 10
    and Min-Dist 2 < M: its second reading reproduces, marked as not the paper's measure."""
    level = {"ot": 10.0, "temporalOT": 50.0, "segMatch": 50.0, "minDist": 2.0}
    for reward, v in level.items():
        for seed in range(3):
            online_fixture(tmp_path, reward, seed, [0.0] * 4, [v + 0.1 * seed] * 4)
    (tmp_path / "dense_references.json").write_text(
        json.dumps({"stick-push-v3": {"expert": 100.0, "random": 0.0}})  # progress = dense
    )
    results.main(["--out", str(tmp_path), "--no-figures"])
    text = (tmp_path / "tables" / "verdicts.md").read_text()
    assert "*cannot tell*" in claim_line(text, 5)
    assert "## Claim 5 on progress (not the paper's measure)" in text
    line = next(x for x in text.splitlines() if x.startswith("- Claim 5 on progress"))
    assert line.startswith(
        "- Claim 5 on progress (drqv2-h256, 4k steps, stick-push-v3): *reproduces*;"
    )
    assert "P(Seg-match > OT) 1.0 [1.0, 1.0]" in line


def test_the_docs_verdicts_are_the_computed_ones():
    """docs/results.md's verdict lines, and the notes under them, are tables/verdicts.md's of the
    committed runs, word for word."""
    computed = (ROOT / "results" / "cpu-repro" / "tables" / "verdicts.md").read_text()
    docs = (ROOT / "docs" / "results.md").read_text()
    lines = [line for line in computed.splitlines() if line.startswith(("- Claim ", "  - "))]
    assert lines and all(line in docs for line in lines)


def test_the_readme_results_block_is_the_computed_one():
    """The README's tables and verdict matrix are tables/headline.md of the committed runs, byte
    for byte, between its two markers."""
    computed = (ROOT / "results" / "cpu-repro" / "tables" / "headline.md").read_text()
    readme = (ROOT / "README.md").read_text()
    block = readme.split("<!-- headline:", 1)[1].split("-->\n", 1)[1].split("<!-- /headline -->")[0]
    assert block == computed
    assert "| 1. Seg-match best or competitive |" in block and "**IQL**" in block


def test_the_verdict_matrix_names_the_deciding_interval_and_the_hinge():
    """A cell: the verdict, the part that decides it (the failing one; else the one that cannot
    tell; else the pass with the least room) and the leave-one-out's hinge."""
    e = lambda lo, hi: verdicts.Estimate((lo + hi) / 2, lo, hi)  # noqa: E731
    parts = [
        verdicts.lies_above(e(-1.0, 3.0), -5.0, "a"),
        verdicts.lies_above(e(-4.0, 2.0), -5.0, "b"),
    ]
    assert verdicts.found_of(parts, "all").deciding == "b -1.0 [-4.0, 2.0]"  # least room: b
    parts.append(verdicts.lies_above(e(-7.0, 1.0), -5.0, "c"))
    found = verdicts.found_of(parts, "all")
    assert (found.verdict, found.deciding) == ("cannot tell", "c -3.0 [-7.0, 1.0]")
    parts.append(verdicts.lies_above(e(-9.0, -6.0), -5.0, "d"))
    found = verdicts.found_of(parts, "all")
    assert (found.verdict, found.deciding) == ("does not reproduce", "d -7.5 [-9.0, -6.0]")
    inside = verdicts.lies_within(e(-1.0, 4.0), 5.0, "x")
    assert inside.verdict == "reproduces" and inside.clearance == pytest.approx(1.0)
    left_out = [("hopper-medium-local", "reproduces"), ("walker2d-medium-local", "cannot tell")]
    assert (
        verdicts.hinge_of("reproduces", left_out, 2) == "it hinges on walker2d-medium (local data)"
    )
    assert (
        verdicts.hinge_of("reproduces", [("hopper-medium-local", "reproduces")], 2)
        == "no single dataset"
    )
    v = verdicts.Verdict(1, "reproduces", "all", "b -1.0 [-4.0, 2.0]", "no single dataset", [])
    matrix = verdicts.verdict_matrix_markdown([("iql, 100k steps", [v])])
    assert (
        "| 1. Seg-match best or competitive | *reproduces*: b -1.0 [-4.0, 2.0]; no single dataset |"
        in matrix
    )
    assert "| claim | iql, 100k steps |" in matrix and "2. Min-Dist" not in matrix


@pytest.mark.slow
def test_the_committed_tables_rebuild_from_the_committed_summaries(tmp_path, monkeypatch):
    """results/cpu-repro/tables/ are what results.py makes of the summaries beside them."""
    monkeypatch.setattr(verdicts, "REPS", 2000)  # the committed tables' replications
    committed = ROOT / "results" / "cpu-repro"
    inputs = [*committed.rglob("summary.json"), committed / results.REFERENCES]
    for summary in inputs:  # the summaries and the older online runs' progress scales
        copy = tmp_path / summary.relative_to(committed)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(summary.read_bytes())
    results.main(["--out", str(tmp_path), "--no-figures"])
    for table in (committed / "tables").iterdir():
        assert (tmp_path / "tables" / table.name).read_bytes() == table.read_bytes(), table.name
