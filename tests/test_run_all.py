"""run_all.sh and its planner run_plan.py: job lists of the dry run, every flag checked before
anything runs, skip and resume only with the same settings, failures reported without stopping the
others, Ctrl-C, immutable SLURM job lists and --quick end to end (tables: tests/test_results.py)."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # every test here runs run_all.sh (pytest -m "not slow" skips them)


def run_all(*flags: str, env: dict | None = None, timeout: float = 600):
    cmd = ["bash", str(ROOT / "run_all.sh"), *flags]
    full_env = {**os.environ, "PYTHON": sys.executable, **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env)


def fake_python(tmp_path: Path, body: str) -> str:
    """A stand-in for `python` in the job lines: results.py, run_plan.py and run_all.sh's own
    `-c` checks go to the real interpreter, a learner's command line runs `body` (bash, with the
    learner's flags in $@)."""
    stub = tmp_path / "fake_python"
    real = f'case "$1" in results.py|run_plan.py|-c) exec {sys.executable} "$@" ;; esac'
    stub.write_text(f"#!/usr/bin/env bash\n{real}\n{body}\n")
    stub.chmod(0o755)
    return str(stub)


# ----- dry run -----
def test_dry_run_job_lists(tmp_path):
    out = tmp_path / "r"
    res = run_all("--dry-run", "--out", str(out))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 23 * 5 * 10  # Table 2: 23 datasets x 5 rewards x 10 seeds
    first = "iql.py --env hopper-medium-replay-v2 --reward oracle --seed 0"
    assert lines[0] == f"{sys.executable} {first} --out {out} --threads 1"
    assert (
        len(run_all("--dry-run", "--suite", "experts", "--out", str(out)).stdout.splitlines())
        == 23 * 4 * 4 * 5
    )
    res = run_all(
        "--dry-run",
        "--envs",
        "local,pen-human-v1",
        "--algo",
        "rebrac-tuned,td3bc",
        "--rewards",
        "segMatch",
        "--seeds",
        "2",
        "--steps",
        "500",
        "--out",
        str(out),
    )
    lines = res.stdout.splitlines()
    assert len(lines) == 4 * 2 * 2
    assert lines[0].endswith(
        "rebrac.py --env hopper-medium-replay-local --reward segMatch --seed 0 "
        f"--out {out} --threads 1 --preset tuned --steps 500"
    )
    assert lines[-1].endswith(
        f"--env pen-human-v1 --reward segMatch --seed 1 --out {out} --threads 1 --td3bc --steps 500"
    )
    res = run_all("--dry-run", "--metric", "euclidean", "--envs", "pen-human-v1", "--out", str(out))
    assert res.stdout.splitlines()[0].endswith(
        f"--out {out}/euclidean --threads 1 --metric euclidean"
    )
    res = run_all(
        "--dry-run",
        "--suite",
        "experts",
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "ot",
        "--experts",
        "1,5",
        "--seeds",
        "1",
        "--out",
        str(out),
    )
    assert res.stdout.splitlines()[1].endswith(f"--out {out}/K5 --threads 1 --n-experts 5")


def test_dry_run_slurm_shows_the_array_script(tmp_path):
    res = run_all(
        "--dry-run",
        "--launcher",
        "slurm",
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "oracle",
        "--seeds",
        "3",
        "--partition",
        "gpu",
        "--time",
        "02:00:00",
        "--mem",
        "8G",
        "--gres",
        "gpu:1",
        "--cpus-per-task",
        "2",
        "--out",
        str(tmp_path),
    )
    assert res.returncode == 0, res.stderr
    script = res.stdout
    for line in (
        "#SBATCH --array=0-2",
        "#SBATCH --partition=gpu",
        "#SBATCH --time=02:00:00",
        "#SBATCH --mem=8G",
        "#SBATCH --gres=gpu:1",
        "#SBATCH --cpus-per-task=2",
    ):
        assert line in script, line
    assert "SLURM_ARRAY_TASK_ID" in script and not (tmp_path / "logs").exists()  # wrote nothing


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--seeds", "0"], "--seeds must be an integer >= 1"),
        (["--suite", "nope"], "--suite must be"),
        (["--bogus"], "unknown flag"),
        (["--steps"], "--steps needs a value"),
        (
            ["--envs", "hoper-medium-v2"],
            "unknown dataset id 'hoper-medium-v2'; did you mean hopper",
        ),
        (["--rewards", "segmatch"], "unknown reward 'segmatch' for iql.py"),
        (["--algo", "iqll"], "--algo: unknown learner 'iqll'"),
        (["--suite", "experts", "--experts", "0"], "--experts (each K) must be an integer >= 1"),
        (["--suite", "experts", "--experts", "abc"], "got 'abc'"),
        (["--suite", "experts", "--experts", ""], "--experts needs a value"),
        (["--suite", "experts", "--experts", "1,1"], "--experts lists K = 1 twice"),
        (["--experts", "5"], "--experts belongs to --suite experts"),
        (["--envs", ""], "--envs needs a value"),
        (["--algo", ","], "--algo needs a value"),
        (["--rewards", ""], "--rewards needs a value"),
        (["--suite", "online", "--algo", "iql"], "--suite online runs drqv2 only"),
        (["--suite", "offline", "--algo", "drqv2"], "drqv2 is --suite online"),
        (["--suite", "online", "--envs", "hopper-medium-v2"], "runs MetaWorld tasks, not hopper"),
        (["--suite", "offline", "--envs", "door-open-v3"], "not the MetaWorld tasks door-open-v3"),
        (["--suite", "online", "--metric", "euclidean"], "--metric is for the offline learners"),
        (["--suite", "offline", "--obs", "pixels"], "--obs is for the online suite"),
        (["--quick", "--suite", "offline"], "--quick runs its own smoke suite"),
        (["--stack-seeds", "--algo", "td3bc"], "--stack-seeds is for IQL lines"),
        (["--suite", "online", "--compile"], "--compile is for IQL lines"),
        (["--suite", "cpu-repro", "--algo", "rebrac"], "--suite cpu-repro fixes its learners"),
        (["--suite", "experts", "--experts", "1,5000"], "--experts: K = 5000 is over 20"),
        (["--out", "r\nx"], "--out holds a control character ($'r\\nx')"),
        (["--partition", "cpu\ntouch X"], "--partition holds a control character"),
        (["--launcher", "slurm", "--partition", "cpu;touch X"], "--partition must be a name"),
        (["--launcher", "slurm", "--time", "12h"], "--time must be SLURM's MM, MM:SS"),
        (["--launcher", "slurm", "--time", "1:02:03:04"], "--time must be SLURM's"),
        (["--launcher", "slurm", "--cpus-per-task", "abc"], "--cpus-per-task must be an integer"),
        (["--launcher", "slurm", "--mem", "8 GB"], "--mem must be a size"),
        (["--launcher", "slurm", "--gres", "gpu:1;x"], "--gres must be SLURM's"),
    ],
)
def test_bad_flags(flags, message, tmp_path):
    res = run_all("--dry-run", "--out", str(tmp_path / "r"), *flags)
    assert res.returncode == 2 and message in res.stderr and res.stdout == "", res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "r").exists()


def test_slurm_flags_in_slurms_forms_pass(tmp_path):
    """Every form of --time SLURM reads, partition lists, sizes and GRES pass the checks (the
    --seeds 0 after them is the first error)."""
    for time_ in ("30", "30:00", "12:00:00", "2-12", "2-12:30", "2-12:30:00"):
        res = run_all("--dry-run", "--launcher", "slurm", "--partition", "cpu,gpu.x_1-a",
                      "--time", time_, "--mem", "8G", "--gres", "gpu:a100:2",
                      "--cpus-per-task", "4", "--seeds", "0")  # fmt: skip
        assert "--seeds must be" in res.stderr, (time_, res.stderr)


def test_a_slurm_flag_cannot_add_lines_to_the_script(tmp_path):
    """--partition $'cpu\\ntouch X' would be a command of the array script, and end its #SBATCH
    block: refused in one line before anything is written or submitted."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "sbatch").write_text(f"#!/usr/bin/env bash\ntouch {tmp_path}/submitted\n")
    (bin_ / "sbatch").chmod(0o755)
    out, env = tmp_path / "r", {"PATH": f"{bin_}:{os.environ['PATH']}"}
    for flag, value in (("--partition", "cpu\ntouch X"), ("--cpus-per-task", "abc")):
        res = run_all("--launcher", "slurm", "--envs", "hopper-medium-v2", "--rewards", "oracle",
                      "--seeds", "1", flag, value, "--out", str(out), env=env)  # fmt: skip
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert flag in res.stderr and "Traceback" not in res.stderr
        assert not out.exists() and not (tmp_path / "submitted").exists()


def test_an_out_that_is_a_file_is_refused(tmp_path):
    """A regular file as --out (or above it): one line, exit 2, nothing run, the file kept."""
    stub = fake_python(tmp_path, f"touch {tmp_path}/ran")
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    for out in (file, file / "sub"):
        res = run_all("--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "1",
                      "--out", str(out), env={"PYTHON": stub})  # fmt: skip
        err = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(err) == 1 and "finished" not in res.stderr, err
        assert f"{file} is a file, not a folder" in err[0]
        assert file.read_text() == "mine" and not (tmp_path / "ran").exists()


def test_run_plan_reads_a_broken_line_as_one_line_error():
    """A job line split by a newline (an unclosed quote): one line each, exit 2, no traceback."""
    broken = "python iql.py --env hopper-medium-v2 --out 'a\nb' --threads 1\n"
    res = subprocess.run([sys.executable, "run_plan.py"], input=broken, capture_output=True,
                         text=True, cwd=ROOT, timeout=120)  # fmt: skip
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and res.stdout == "" and "Traceback" not in res.stderr, res.stderr
    assert len(err) == 2 and all("No closing quotation" in line for line in err)


def test_cpu_repro_suite_runs_its_blocks_in_the_protocols_order(tmp_path):
    """results/README.md's blocks 5, 8 and 9 on their dataset and task: ReBRAC tuned x 5 rewards
    (OT and Seg-match first), the online grid (OT and Seg-match first, then its oracle), then
    TD3+BC untuned x the four labelers, last (the issue's "if compute remains")."""
    envs = "hopper-medium-replay-local,stick-push-v3"
    res = run_all("--dry-run", "--suite", "cpu-repro", "--envs", envs, "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    kinds = ["rebrac" if "--preset tuned" in x else "td3bc" if "--td3bc" in x else
             "grid" if "online-grid" in x else "other" for x in lines]  # fmt: skip
    order = [k for i, k in enumerate(kinds) if k not in kinds[:i]]
    assert order[-3:] == ["rebrac", "grid", "td3bc"]
    assert (kinds.count("rebrac"), kinds.count("grid"), kinds.count("td3bc")) == (15, 13, 12)
    of = {kind: [x for x, k in zip(lines, kinds, strict=True) if k == kind] for kind in kinds}
    rewards = [x.split("--reward ")[1].split()[0] for x in of["td3bc"]]
    assert rewards == [r for r in ("ot", "segMatch", "temporalOT", "minDist") for _ in range(3)]
    grid = of["grid"]
    assert "--reward ot --seed 0" in grid[0] and "--reward segMatch --seed 0" in grid[1]
    assert "--reward oracle" in grid[-1] and "--metric" not in grid[-1]


def test_the_second_grid_runs_on_the_task_the_screening_rule_picked(tmp_path):
    """The second screening's task rule picked door-open-v3: its grid (500k env steps, in
    online-grid-2/) runs OT and Seg-match seed by seed, then TemporalOT and Min-Dist, in the
    grid's cost space, then the sparse oracle and the dense reward without cost flags."""
    res = run_all("--dry-run", "--suite", "cpu-repro", "--envs", "door-open-v3", "--out",
                  str(tmp_path))  # fmt: skip
    assert res.returncode == 0, res.stderr
    grid = [x for x in res.stdout.splitlines() if "online-grid-2" in x]
    rewards = [x.split("--reward ")[1].split()[0] for x in grid]
    seeds = [int(x.split("--seed ")[1].split()[0]) for x in grid]
    assert rewards == ["ot", "segMatch"] * 3 + ["temporalOT", "minDist"] * 3 + ["oracle", "dense"]
    assert seeds == [0, 0, 1, 1, 2, 2] * 2 + [0, 0]
    assert all("--task door-open-v3" in x and "--steps 500000" in x for x in grid)
    assert all("--cost-features state-z --metric euclidean" in x for x in grid[:12])
    assert not any("--metric" in x or "--cost-features" in x for x in grid[12:])


def test_suites_keep_their_own_flags(tmp_path):
    out = tmp_path / "r"
    res = run_all(
        "--dry-run", "--suite", "all", "--envs", "mujoco", "--seeds", "1", "--out", str(out)
    )
    assert res.returncode == 0 and "drqv2" not in res.stdout  # no DrQ-v2 job on hopper
    assert "no MetaWorld task in --envs: the online suite is left out" in res.stderr
    mixed = ["--envs", "hopper-medium-v2,door-open-v3", "--metric", "euclidean", "--obs", "pixels"]
    res = run_all("--dry-run", "--suite", "all", *mixed, "--seeds", "1", "--out", str(out))
    online = [x for x in res.stdout.splitlines() if "drqv2.py" in x]
    offline = [x for x in res.stdout.splitlines() if "iql.py" in x]
    assert len(online) == 4 and all("--obs pixels" in x and "--metric" not in x for x in online)
    assert offline and all("--metric euclidean" in x and "door-open" not in x for x in offline)
    assert "--metric euclidean: applied to the offline and experts suites only" in res.stderr
    flags = ["--algo", "iql,td3bc", "--envs", "hopper-medium-v2", "--rewards", "ot", "--seeds", "2"]
    res = run_all("--dry-run", "--stack-seeds", *flags, "--out", str(out))
    assert "--stack-seeds: applied to the IQL lines only" in res.stderr


def iql_summary(folder: Path, env: str, reward: str, seed: int, steps: int, done: int, **flags):
    """A summary.json as iql.py (with --seeds or --compile: iql_stacked.py) writes it for these
    flags (its resolved config)."""
    import iql
    import iql_stacked

    learner = iql_stacked if {"seeds", "compile"} & set(flags) else iql
    args = learner.resolve(learner.Args(env=env, reward=reward, seed=seed, steps=steps, **flags))
    d = folder / f"{env}__iql__{reward}__{seed}"
    d.mkdir(parents=True)
    config = json.loads(json.dumps(dataclasses.asdict(args)))
    summary = {"steps": done, "total_steps": steps, "config": config}
    (d / "summary.json").write_text(json.dumps(summary))
    return d


def test_finished_runs_are_skipped_and_unfinished_ones_resumed(tmp_path):
    out = tmp_path / "r"
    iql_summary(out, "hopper-medium-v2", "oracle", 0, 10, 10, out=str(tmp_path / "elsewhere"))
    half = iql_summary(out, "hopper-medium-v2", "oracle", 1, 10, 5)
    (half / "checkpoint.pt").write_bytes(b"")
    flags = ["--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "3", "--steps", "10"]
    res = run_all("--dry-run", *flags, "--out", str(out))
    lines = res.stdout.splitlines()
    assert len(lines) == 2 and "skip (finished)" in res.stderr  # --out is no setting of the run
    assert lines[0].endswith("--seed 1 --out " + str(out) + " --threads 1 --steps 10 --resume")
    assert "--seed 2" in lines[1] and "--resume" not in lines[1]


def test_a_run_of_other_settings_is_neither_reused_nor_overwritten(tmp_path):
    out = tmp_path / "r"
    done = iql_summary(out, "hopper-medium-v2", "oracle", 0, 200, 200)
    before = (done / "summary.json").read_text()
    flags = ["--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "2"]
    res = run_all("--dry-run", *flags, "--steps", "400", "--out", str(out))
    assert res.returncode == 0 and len(res.stdout.splitlines()) == 1 and "--seed 1" in res.stdout
    assert f"{done} holds a run of other settings (steps 200 (recorded) vs 400)" in res.stderr
    stub = fake_python(tmp_path, "exit 0")
    res = run_all(*flags, "--steps", "400", "--out", str(out), env={"PYTHON": stub})
    assert "nothing to run" not in res.stderr and (done / "summary.json").read_text() == before
    res = run_all("--dry-run", *flags, "--steps", "200", "--out", str(out))
    assert "skip (finished)" in res.stderr and "--seed 0" not in res.stdout


def test_a_half_finished_stacked_cell_runs_its_missing_seeds_only(tmp_path):
    out = tmp_path / "r"
    flags = ["--dry-run", "--envs", "hopper-medium-v2", "--rewards", "oracle", "--stack-seeds",
             "--steps", "10", "--out", str(out)]  # fmt: skip
    iql_summary(out, "hopper-medium-v2", "oracle", 0, 10, 10)  # seed 0 finished
    res = run_all(*flags, "--seeds", "3")
    assert res.returncode == 0 and "skip (finished)" in res.stderr
    assert [line.split("--seeds ")[1].split(" --")[0] for line in res.stdout.splitlines()] == [
        "1 2"
    ]
    (iql_summary(out, "hopper-medium-v2", "oracle", 1, 10, 5) / "checkpoint.pt").write_bytes(b"")
    lines = run_all(*flags, "--seeds", "3").stdout.splitlines()  # 1 started, 2 new: two lines
    assert "--seeds 1 --out" in lines[0] and lines[0].endswith("--resume")
    assert "--seeds 2 --out" in lines[1] and "--resume" not in lines[1]


def test_runs_of_other_settings_are_counted_and_overwrite_replaces_them(tmp_path):
    out, stub = tmp_path / "r", fake_python(tmp_path, 'echo "$@" >> ' + str(tmp_path / "ran"))
    done = iql_summary(out, "hopper-medium-v2", "oracle", 0, 40, 40)
    flags = ["--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "1", "--steps", "60",
             "--out", str(out)]  # fmt: skip
    res = run_all(*flags, env={"PYTHON": stub})
    assert res.returncode == 1 and "nothing to run" not in res.stderr
    assert "nothing ran" in res.stderr and "another --out" in res.stderr
    assert "--overwrite" in res.stderr and not (tmp_path / "ran").exists()
    res = run_all(*flags, "--overwrite", env={"PYTHON": stub})
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "ran").read_text().strip().endswith("--steps 60 --overwrite")
    assert f"overwrite: {done}" in res.stderr


def test_paths_with_spaces_and_non_ascii_are_quoted(tmp_path):
    out = tmp_path / "with space" / "é"
    res = run_all("--dry-run", "--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "1",
                  "--out", str(out))  # fmt: skip
    assert res.returncode == 0 and f"--out '{out}' --threads 1" in res.stdout
    stub = fake_python(tmp_path, 'printf "%s\\n" "$@" > "$(dirname "$0")/args"')
    res = run_all("--envs", "hopper-medium-v2", "--rewards", "oracle", "--seeds", "1", "--out",
                  str(out), env={"PYTHON": stub})  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert str(out) in (tmp_path / "args").read_text().splitlines()  # one argument, as given
    (status,) = out.glob("logs/*/status.txt")
    assert status.read_text().startswith("0\t")
    res = run_all(
        "--dry-run", "--launcher", "slurm", "--envs", "hopper-medium-v2", "--out", str(out)
    )
    assert res.returncode == 2 and "no spaces" in res.stderr


def test_two_invocations_in_the_same_second_log_apart(tmp_path):
    """The same job list twice at once, one of them failing: each reports its own runs."""
    stub = fake_python(tmp_path, 'sleep 1; exit "$FAIL"')
    cmd = ["bash", str(ROOT / "run_all.sh"), "--envs", "hopper-medium-v2", "--rewards", "oracle",
           "--seeds", "1", "--steps", "10", "--out", str(tmp_path / "r")]  # fmt: skip
    envs = [{**os.environ, "PYTHON": stub, "FAIL": fail} for fail in ("3", "0")]
    procs = [subprocess.Popen(cmd, env=e, stderr=subprocess.PIPE, text=True) for e in envs]
    errs = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [1, 0], errs
    assert "all 1 run(s) finished" in errs[1] and "1 run(s) failed" in errs[0]
    assert len(list((tmp_path / "r" / "logs").iterdir())) == 2


# ----- running -----
def test_a_failing_run_does_not_stop_the_others(tmp_path):
    marks = tmp_path / "ran"
    marks.mkdir()
    body = f'seed=$(echo "$@" | sed "s/.*--seed \\([0-9]*\\).*/\\1/")\ntouch {marks}/$seed\n'
    body += 'if [ "$seed" = 1 ]; then echo "boom: a broken run" >&2; exit 3; fi'
    stub = fake_python(tmp_path, body)
    res = run_all(
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "oracle",
        "--seeds",
        "3",
        "--jobs",
        "2",
        "--out",
        str(tmp_path / "r"),
        env={"PYTHON": stub},
    )
    assert res.returncode == 1
    assert sorted(p.name for p in marks.iterdir()) == ["0", "1", "2"]  # all three ran
    assert (
        "1 run(s) failed" in res.stderr
        and "exit 3" in res.stderr
        and "boom: a broken run" in res.stderr
    )


def test_ctrl_c_stops_the_runs_it_started(tmp_path):
    pids = tmp_path / "pids"
    pids.mkdir()
    stub = fake_python(tmp_path, f"echo $$ > {pids}/$$\nexec sleep 300")
    cmd = [
        "bash",
        str(ROOT / "run_all.sh"),
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "oracle",
        "--seeds",
        "2",
        "--jobs",
        "2",
        "--out",
        str(tmp_path / "r"),
    ]
    # SIGINT as a terminal delivers it: a shell that starts with it ignored (pytest launched
    # with `cmd &` from a script) cannot trap it, and this test would hang instead.
    proc = subprocess.Popen(
        cmd,
        env={**os.environ, "PYTHON": stub},
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 30
    while len(list(pids.iterdir())) < 2 and time.time() < deadline:
        time.sleep(0.05)
    children = [int(p.name) for p in pids.iterdir()]
    assert len(children) == 2
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    time.sleep(0.2)
    assert not any(alive(pid) for pid in children)


HOLDER = """import fcntl, os, sys, time
lock = open(sys.argv[1], "a")
fcntl.flock(lock, fcntl.LOCK_EX)  # as bookkeeping.claim_run_dir holds a run folder
open(os.path.join(sys.argv[2], str(os.getpid())), "w").close()
time.sleep(300)
"""


def hup_default() -> None:
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def test_a_closed_terminal_stops_the_runs_it_started(tmp_path):
    """SIGHUP (a closed terminal, a dropped ssh) stops the runs as Ctrl-C does: exit 129, the
    learner gone and its lock released."""
    pids, lock, holder = tmp_path / "pids", tmp_path / ".lock", tmp_path / "holder.py"
    pids.mkdir()
    holder.write_text(HOLDER)
    stub = fake_python(tmp_path, f"exec {sys.executable} {holder} {lock} {pids}")
    cmd = ["bash", str(ROOT / "run_all.sh"), "--envs", "hopper-medium-v2", "--rewards", "oracle",
           "--seeds", "1", "--out", str(tmp_path / "r")]  # fmt: skip
    # SIGHUP not ignored (a pytest under nohup): a shell that starts with it ignored cannot trap it
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHON": stub}, stderr=subprocess.PIPE,
                            text=True, preexec_fn=hup_default)  # fmt: skip
    deadline = time.time() + 60
    while not list(pids.iterdir()) and time.time() < deadline:
        time.sleep(0.05)
    children = [int(p.name) for p in pids.iterdir()]
    try:
        assert len(children) == 1
        proc.send_signal(signal.SIGHUP)
        assert proc.wait(timeout=30) == 129
        time.sleep(0.2)
        assert not any(alive(pid) for pid in children)
        with open(lock, "a") as f:  # free: taken at once
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        for pid in children:  # on failure, the learner this test started
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by init, does not count)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


# ----- the project's environment, found in every mode (no activated venv needed) -----
def new_shell(**env) -> dict:
    """The environment of a new shell: no activated venv, no $PYTHON, the venv not on PATH."""
    clean = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHON")}
    venv_bin = str(Path(sys.prefix) / "bin")
    clean["PATH"] = os.pathsep.join(p for p in clean["PATH"].split(os.pathsep) if p != venv_bin)
    return {**clean, **env}


def run_all_in(env: dict, *flags: str, timeout: float = 600):
    cmd = ["bash", str(ROOT / "run_all.sh"), *flags]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def test_run_all_uses_the_project_venv_without_an_activated_one(tmp_path):
    if not (Path(sys.prefix) / ".installed").exists():
        pytest.skip("this interpreter's venv was not made by setup_env.sh")
    env = new_shell(VENV=sys.prefix, D4RL_DATASET_DIR=str(tmp_path / "d4rl"), OMP_NUM_THREADS="1")
    flags = ["--envs", "hopper-medium-v2", "--rewards", "segMatch", "--seeds", "2"]
    res = run_all_in(env, "--dry-run", "--suite", "offline", "--algo", "iql", *flags)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    assert len(res.stdout.splitlines()) == 2 and res.stdout.startswith("python iql.py")
    out = tmp_path / "r"  # a real (tiny) run, in that same new shell
    res = run_all_in(env, "--envs", "hopper-medium-replay-local", "--rewards", "segMatch",
                     "--seeds", "1", "--steps", "20", "--eval-every", "20", "--eval-episodes",
                     "1", "--out", str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert (out / "hopper-medium-replay-local__iql__segMatch__0" / "summary.json").exists()


def test_a_venv_without_the_project_is_one_line(tmp_path):
    """A venv lacking the packages (here: a bare one), and a set-up that cannot install."""
    bare = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(bare)], check=True)
    (bare / ".installed").touch()
    res = run_all_in(new_shell(VENV=str(bare)), "--dry-run", "--envs", "hopper-medium-v2")
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(err) == 1 and "Traceback" not in res.stderr
    assert "lacks torch" in err[0] and "pip install -e ." in err[0]
    no_index = dict(PIP_NO_INDEX="1", PIP_FIND_LINKS=str(tmp_path / "none"),
                    PIP_CONFIG_FILE=os.devnull)  # fmt: skip
    res = run_all_in(new_shell(VENV=str(tmp_path / "new"), **no_index), "--dry-run")
    err = [line for line in res.stderr.strip().splitlines() if not line.startswith("setting up")]
    assert res.returncode == 2 and len(err) == 1, res.stderr
    assert "could not set up" in err[0] and "README" in err[0]


# ----- --quick, at a CI budget -----
def test_quick_end_to_end(tmp_path):
    out = tmp_path / "r"
    env = {"D4RL_DATASET_DIR": str(tmp_path / "d4rl"), "OMP_NUM_THREADS": "1"}
    res = run_all(
        "--quick",
        "--steps",
        "60",
        "--eval-every",
        "30",
        "--eval-episodes",
        "1",
        "--out",
        str(out),
        env=env,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "SMOKE-SCALE" in res.stderr and "Reproducing the paper" in res.stderr
    summaries = sorted(out.glob("*/summary.json"))
    assert len(summaries) == 6  # oracle and the four labelers, and one online MetaWorld run
    online = json.loads(
        (out / "button-press-topdown-v3__drqv2-h256__segMatch__0" / "summary.json").read_text()
    )
    assert online["algo"] == "drqv2-h256" and online["steps"] >= 60
    assert (out / "tables" / "iql_60.md").exists() and (
        out / "figures" / "iql_60_curves.png"
    ).exists()
    again = run_all(
        "--quick",
        "--steps",
        "60",
        "--eval-every",
        "30",
        "--eval-episodes",
        "1",
        "--out",
        str(out),
        env=env,
    )
    assert again.returncode == 0 and "nothing to run" in again.stderr


# ----- a real single-node SLURM (installed by .ci/run; skipped where it cannot start) -----
SLURM_CONF = """ClusterName=localtest
SlurmctldHost={host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={base}/munge/munge.socket.2
CredType=cred/munge
SlurmctldPort=6817
SlurmdPort=6818
StateSaveLocation={base}/state
SlurmdSpoolDir={base}/spool
SlurmctldPidFile={base}/slurmctld.pid
SlurmdPidFile={base}/slurmd.pid
SlurmctldLogFile={base}/log/slurmctld.log
SlurmdLogFile={base}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
MailProg=/bin/true
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
NodeName={host} NodeAddr=127.0.0.1 CPUs=2 RealMemory=1000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""


def _port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def start_slurm(base: Path, env: dict, pids: list) -> None:
    """munged, then slurmctld and slurmd, each PID recorded; skips the test if they do not start."""
    key = base / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    munge = ["munged", f"--socket={base}/munge/munge.socket.2", f"--key-file={key}"]
    munge += [f"--pid-file={base}/munged.pid", f"--seed-file={base}/munge.seed"]
    munge += [f"--log-file={base}/log/munged.log", "--num-threads=1"]
    started = subprocess.run(munge, capture_output=True, text=True, timeout=30)
    if started.returncode != 0:
        pytest.skip(f"munged did not start: {started.stderr.strip()}")
    pids.append(int((base / "munged.pid").read_text()))
    conf = env["SLURM_CONF"]
    quiet = dict(env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for daemon in (["slurmctld", "-D", "-c", "-f", conf], ["slurmd", "-D", "-f", conf]):
        pids.append(subprocess.Popen(daemon, start_new_session=True, **quiet).pid)
    deadline = time.time() + 60
    while time.time() < deadline:
        state = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True)
        if state.stdout.strip() == "idle":
            return
        time.sleep(0.3)
    pytest.skip("the local SLURM did not come up within 60 s")


def stop_slurm(env: dict, pids: list) -> None:
    """Cancel every job and wait for the queue to empty, then stop the daemons by their PIDs."""
    subprocess.run(["scancel", "--user=root"], env=env, capture_output=True)
    deadline = time.time() + 30
    while time.time() < deadline:
        queue = subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True)
        if not queue.stdout.strip():
            break
        time.sleep(0.3)
    for pid in reversed(pids):
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    time.sleep(1.0)


@pytest.fixture
def slurm():
    """A single-node SLURM on localhost; yields the environment for SLURM clients."""
    import shutil
    import tempfile

    tools = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo", "scancel")
    if os.geteuid() != 0 or any(shutil.which(t) is None for t in tools):
        pytest.skip("SLURM is not installed here (or not root): .ci/run installs slurm-wlm")
    if not (_port_free(6817) and _port_free(6818)):
        pytest.skip("SLURM ports 6817/6818 are taken by another cluster")
    base = Path(tempfile.mkdtemp(prefix="otirl-slurm-"))  # munged wants o+x on every parent
    base.chmod(0o755)
    for sub in ("munge", "state", "spool", "log"):
        (base / sub).mkdir()
        (base / sub).chmod(0o755)
    host = subprocess.run(["hostname", "-s"], capture_output=True, text=True).stdout.strip()
    conf = base / "slurm.conf"
    conf.write_text(SLURM_CONF.format(host=host, base=base))
    env, pids = {**os.environ, "SLURM_CONF": str(conf)}, []
    try:
        start_slurm(base, env, pids)
        yield env
    finally:
        stop_slurm(env, pids)
        shutil.rmtree(base, ignore_errors=True)


def test_slurm_array_of_two_tiny_runs(slurm, tmp_path):
    out = tmp_path / "r"
    env = {**slurm, "D4RL_DATASET_DIR": str(tmp_path / "d4rl"), "OMP_NUM_THREADS": "1"}
    subprocess.run(
        [sys.executable, "make_dataset.py", "--env", "hopper-medium-replay-local"],
        cwd=ROOT,
        env=env,
        check=True,
        capture_output=True,
    )
    res = run_all(
        "--launcher",
        "slurm",
        "--envs",
        "hopper-medium-replay-local",
        "--rewards",
        "oracle,segMatch",
        "--seeds",
        "1",
        "--steps",
        "20",
        "--eval-every",
        "10",
        "--eval-episodes",
        "1",
        "--out",
        str(out),
        env=env,
    )
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip().split(";")[0]
    assert job_id.isdigit(), res.stdout
    deadline = time.time() + 240
    while time.time() < deadline:
        queue = subprocess.run(
            ["squeue", "-h", "-j", job_id], env=env, capture_output=True, text=True
        )
        if not queue.stdout.strip():
            break
        time.sleep(0.5)
    logs = "".join(p.read_text() for p in (out / "logs").rglob("slurm-*.log"))
    summaries = sorted(out.glob("*/summary.json"))
    assert len(summaries) == 2, logs[-3000:]
    for path in summaries:
        s = json.loads(path.read_text())
        assert s["steps"] == s["total_steps"] == 20


def test_stack_seeds_puts_a_cells_seeds_in_one_iql_process(tmp_path):
    out = tmp_path / "r"
    res = run_all(
        "--dry-run",
        "--stack-seeds",
        "--compile",
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "ot",
        "--seeds",
        "3",
        "--algo",
        "iql,td3bc",
        "--out",
        str(out),
    )
    lines = res.stdout.splitlines()
    assert lines[0].endswith(
        f"iql_stacked.py --env hopper-medium-v2 --reward ot --seeds 0 1 2 --out {out} --threads 1 "
        "--compile"
    )
    assert len(lines) == 1 + 3  # TD3+BC keeps one process per seed, and has no --compile
    assert not any("--compile" in line for line in lines[1:])
    for s in range(3):
        iql_summary(out, "hopper-medium-v2", "ot", s, 10**6, 10**6, seeds=(0, 1, 2), compile=True)
    res = run_all(
        "--dry-run",
        "--stack-seeds",
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "ot",
        "--seeds",
        "3",
        "--out",
        str(out),
    )
    assert res.stdout == "" and "skip (finished)" in res.stderr


def test_a_submitted_job_list_never_changes(tmp_path):
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "sbatch").write_text("#!/usr/bin/env bash\necho 4242\n")  # a mock submission
    (bin_ / "sbatch").chmod(0o755)
    out = tmp_path / "r"
    env = {"PATH": f"{bin_}:{os.environ['PATH']}"}
    flags = ["--launcher", "slurm", "--envs", "hopper-medium-v2", "--out", str(out)]
    first = run_all(*flags, "--rewards", "oracle", "--seeds", "2", env=env)
    assert first.returncode == 0 and first.stdout.strip() == "4242", first.stderr
    (list_1,) = (out / "logs").glob("*/jobs.txt")
    text_1 = list_1.read_text()
    script = (list_1.parent / "run_all.sbatch").read_text()
    assert f"{list_1})" in script and "#SBATCH --array=0-1" in script
    run_all("--dry-run", *flags, "--rewards", "ot", "--seeds", "3", env=env)
    second = run_all(*flags, "--rewards", "ot", "--seeds", "3", env=env)
    assert second.returncode == 0
    lists = sorted((out / "logs").glob("*/jobs.txt"))
    assert len(lists) == 2 and list_1.read_text() == text_1  # the queued array reads its own list
