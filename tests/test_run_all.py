"""run_all.sh and results.py: job lists of the dry run, skip and resume, failures reported without
stopping the others, Ctrl-C, aggregation into tables and figures, and --quick end to end."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import results

ROOT = Path(__file__).resolve().parents[1]


def run_all(*flags: str, env: dict | None = None, timeout: float = 600):
    cmd = ["bash", str(ROOT / "run_all.sh"), *flags]
    full_env = {**os.environ, "PYTHON": sys.executable, **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env)


def fake_python(tmp_path: Path, body: str) -> str:
    """A stand-in for `python` in the job lines: results.py goes to the real interpreter, a
    learner's command line runs `body` (bash, with the learner's flags in $@)."""
    stub = tmp_path / "fake_python"
    real = f'if [ "$1" = results.py ]; then exec {sys.executable} "$@"; fi'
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
    assert (
        "SLURM_ARRAY_TASK_ID" in script
        and (tmp_path / "logs" / "jobs.txt").read_text().count("\n") == 3
    )


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--seeds", "0"], "--seeds must be an integer >= 1"),
        (["--suite", "nope"], "--suite must be"),
        (["--bogus"], "unknown flag"),
        (["--steps"], "--steps needs a value"),
    ],
)
def test_bad_flags(flags, message, tmp_path):
    res = run_all("--dry-run", "--out", str(tmp_path), *flags)
    assert res.returncode == 2 and message in res.stderr and res.stdout == ""


def test_finished_runs_are_skipped_and_unfinished_ones_resumed(tmp_path):
    out = tmp_path / "r"
    done = out / "hopper-medium-v2__iql__oracle__0"
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"steps": 10, "total_steps": 10}))
    half = out / "hopper-medium-v2__iql__oracle__1"
    half.mkdir()
    (half / "summary.json").write_text(json.dumps({"steps": 5, "total_steps": 10}))
    (half / "checkpoint.pt").write_bytes(b"")
    res = run_all(
        "--dry-run",
        "--envs",
        "hopper-medium-v2",
        "--rewards",
        "oracle",
        "--seeds",
        "3",
        "--out",
        str(out),
    )
    lines = res.stdout.splitlines()
    assert len(lines) == 2 and "skip (finished)" in res.stderr
    assert lines[0].endswith("--seed 1 --out " + str(out) + " --threads 1 --resume")
    assert "--seed 2" in lines[1] and "--resume" not in lines[1]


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
    proc = subprocess.Popen(
        cmd, env={**os.environ, "PYTHON": stub}, stderr=subprocess.PIPE, text=True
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


def alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by init, does not count)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


# ----- aggregation -----
def fixture_summary(folder: Path, algo, env, reward, seed, scores, k=1, metric="cosine"):
    d = folder / f"{env}__{algo}__{reward}__{seed}"
    d.mkdir(parents=True)
    hist = [{"step": 1000 * (i + 1), "normalized_score": s} for i, s in enumerate(scores)]
    s = {
        "algo": algo,
        "env": env,
        "reward": reward,
        "seed": seed,
        "steps": 1000 * len(scores),
        "total_steps": 1000 * len(scores),
        "normalized_scores": hist,
        "normalized_score_avg4": sum(scores[-4:]) / len(scores[-4:]),
        "config": {"n_experts": k, "metric": metric},
    }
    (d / "summary.json").write_text(json.dumps(s))


def test_aggregation_tables_and_figures(tmp_path):
    out = tmp_path / "r"
    for seed, (a, b) in enumerate([(50, 70), (60, 80)]):
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "segMatch", seed, [a] * 4)
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "ot", seed, [b] * 4)
        fixture_summary(out, "iql", "hopper-medium-replay-v2", "oracle", seed, [90] * 4)
        fixture_summary(out / "K5", "iql", "hopper-medium-replay-v2", "ot", seed, [b - 10] * 4, k=5)
    fixture_summary(out, "iql", "antmaze-umaze-v2", "minDist", 0, [10, 20, 30, 40, 50])
    unfinished = out / "hopper-medium-v2__iql__ot__0"
    fixture_summary(out, "iql", "hopper-medium-v2", "ot", 0, [1.0])
    s = json.loads((unfinished / "summary.json").read_text())
    (unfinished / "summary.json").write_text(json.dumps(s | {"total_steps": 10**6}))
    written = results.main(["--out", str(out)])
    table = (out / "tables" / "iql.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| hopper-medium-replay |"))
    cells = [c.strip() for c in row.split("|")[2:-1]]
    assert cells[0:2] == ["90.0 ± 0.0 (2)", "94.66"]  # oracle: ours (seeds) | the paper's Table 2
    assert cells[2:4] == ["**75.0 ± 5.0 (2)**", "65.59"]  # OT, the row's best: bold
    assert cells[6:8] == ["55.0 ± 5.0 (2)", "87.69"]  # Seg-match, < 95% of 75: not bold
    assert "| antmaze-umaze-play |" in table and "35.0 ± 0.0 (1)" in table  # avg4 of the last 4
    assert "hopper-medium |" not in table  # unfinished runs are left out
    assert "| MuJoCo-total (1 rows) | 90.0 | 94.66 | 75.0 | 65.59 |" in table
    with open(out / "tables" / "iql.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["row"] == "hopper-medium-replay" and float(rows[0]["ot_mean"]) == 75.0
    assert (out / "tables" / "iql_K5.md").exists()
    for name in ("iql_aggregate.png", "iql_curves.png", "iql_versus_K.png"):
        path = out / "figures" / name
        assert path in written and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_rows_and_numbers():
    assert results.paper_row("hopper-medium-replay-local") == "hopper-medium-replay"
    assert results.paper_row("antmaze-umaze-v2") == "antmaze-umaze-play"
    assert results.paper_row("D4RL/pen/human-v2") == "pen-human"
    assert (
        results.paper_row("door-open-v3") == "door-open-v2"
        and results.domain("door-open-v2") == "Metaworld"
    )
    assert results.paper_row("basketball-v3") == "basketball-v3"
    paper = results.load_paper()
    assert paper[("iql", "hopper-medium-replay", "segMatch")][:2] == (87.69, 1.1)  # Table 2
    assert paper[("rebrac-tuned", "pen-human", "ot")][2] == "7"
    assert paper[("drqv2", "stick-push-v2", "temporalOT")][0] == 98.19  # Table 12
    assert paper[("td3bc", "MuJoCo-total", "oracle")][0] == 682.93  # Table 8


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
        (out / "button-press-topdown-v3__drqv2__segMatch__0" / "summary.json").read_text()
    )
    assert online["algo"] == "drqv2" and online["steps"] >= 60
    assert (out / "tables" / "iql.md").exists() and (out / "figures" / "iql_curves.png").exists()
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
    logs = "".join(p.read_text() for p in (out / "logs").glob("slurm-*.log"))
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
        f"iql.py --env hopper-medium-v2 --reward ot --seeds 0 1 2 --out {out} --threads 1 --compile"
    )
    assert len(lines) == 1 + 3  # TD3+BC keeps one process per seed, and has no --compile
    assert not any("--compile" in line for line in lines[1:])
    for s in range(3):
        d = out / f"hopper-medium-v2__iql__ot__{s}"
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps({"steps": 1, "total_steps": 1}))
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
