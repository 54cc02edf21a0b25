"""Tests of bookkeeping.py, the learners' shared run bookkeeping: flag checks, device set-up, RNG
state, the run folder's rules (one configuration, one process), atomic writes, checkpoints and
their config check, non-finite losses, strict summary.json and --track (W&B, offline)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

import bookkeeping as bk

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    out: str = "results"
    resume: bool = False
    overwrite: bool = False
    device: str = "cpu"
    threads: int = 1
    log_every: int = 10
    lr: float = 1e-3
    hidden: tuple[int, ...] = (4, 4)
    track: bool = False
    wandb_project: str = "otirl-min"
    wandb_entity: str | None = None


def test_check_flags_names_the_flag():
    checks = {"lr": bk.POSITIVE, "threads": bk.AT_LEAST_1}
    bk.check_flags(Args(), checks)
    with pytest.raises(bk.UsageError, match=r"^--lr must be > 0 and finite, got nan$"):
        bk.check_flags(Args(lr=math.nan), checks)


@pytest.mark.parametrize("device", ["tpu", "nonsense", "cuda:0"])
def test_unusable_devices_are_one_line_errors(device):
    if device.startswith("cuda") and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(bk.UsageError, match=f"--device {device} is not usable") as e:
        bk.setup_device(Args(device=device))
    assert "\n" not in str(e.value)


def test_one_line_errors_exit_codes(capsys):
    for error, code in ((bk.UsageError("bad flag"), 2), (bk.Diverged("step 3: x is nan"), 1)):
        with pytest.raises(SystemExit) as exit_info, bk.one_line_errors("prog.py"):
            raise error
        assert exit_info.value.code == code
        assert capsys.readouterr().err == f"prog.py: error: {error}\n"


def test_rng_state_round_trip():
    gen = torch.Generator().manual_seed(3)
    bk.seed_everything(1)
    state = bk.rng_state("cpu", gen)
    first = (torch.rand(2), np.random.rand(2), random.random(), torch.rand(2, generator=gen))  # noqa: NPY002
    bk.seed_everything(2)
    gen.manual_seed(5)
    bk.set_rng_state(state, "cpu", gen)
    again = (torch.rand(2), np.random.rand(2), random.random(), torch.rand(2, generator=gen))  # noqa: NPY002
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_atomic_write_uses_a_per_process_temporary(tmp_path, monkeypatch):
    seen = []
    real = os.replace
    monkeypatch.setattr(
        os, "replace", lambda src, dst: (seen.append(Path(src).name), real(src, dst))
    )
    bk.atomic_write(tmp_path / "f.json", lambda tmp: tmp.write_text("{}"))
    assert seen == [f"f.json.{os.getpid()}.tmp"] and (tmp_path / "f.json").read_text() == "{}"


def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_text("old")

    def write_half_then_fail(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        bk.atomic_write(path, write_half_then_fail)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_recorded_paths_are_relative_below_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert bk.recorded_path(str(tmp_path / "results" / "x")) == "results/x"
    assert bk.recorded_path(str(tmp_path)) == "."
    assert bk.recorded_path("results/x") == "results/x" and bk.recorded_path(None) is None
    assert bk.recorded_path("/elsewhere/data.hdf5") == "/elsewhere/data.hdf5"  # as given
    flags = dataclasses.make_dataclass("Flags", [("out", str), ("dataset", str)])
    config = bk.config_of(flags(out=str(tmp_path / "r"), dataset=str(tmp_path / "d")))
    assert config["out"] == "r" and config["dataset"] == "d"


def test_a_run_folder_holds_one_configuration(tmp_path):
    run = tmp_path / "env__algo__ot__0"
    bk.claim_run_dir(run, Args())  # a fresh folder
    (run / "events.out.tfevents.1").write_text("")
    bk.claim_run_dir(run, Args())  # killed before its first save: nothing to resume
    (run / "summary.json").write_text("{}")
    with pytest.raises(bk.UsageError, match="already holds a run") as e:
        bk.claim_run_dir(run, Args())
    assert all(w in str(e.value) for w in ("--resume", "--out", "--overwrite"))
    with pytest.raises(bk.UsageError, match="no checkpoint.pt"):
        bk.claim_run_dir(run, Args(resume=True))
    (run / "checkpoint.pt").write_text("")
    bk.claim_run_dir(run, Args(resume=True))  # resuming is what the folder is for
    bk.claim_run_dir(run, Args(overwrite=True))
    assert sorted(p.name for p in run.iterdir()) == [bk.LOCK]
    with pytest.raises(bk.UsageError, match="give one"):
        bk.claim_run_dir(run, Args(resume=True, overwrite=True))
    (tmp_path / "a-file").write_text("")
    with pytest.raises(bk.UsageError, match="cannot use"):
        bk.claim_run_dir(tmp_path / "a-file" / "run", Args())
    release_run_dirs()


@pytest.mark.slow
def test_one_process_per_run_folder(tmp_path):
    run = tmp_path / "run"
    bk.claim_run_dir(run, Args())
    code = (
        "import sys, bookkeeping as bk\n"
        "from tests.test_bookkeeping import Args\n"
        "with bk.one_line_errors('x.py'):\n"
        f"    bk.claim_run_dir(bk.Path({str(run)!r}), Args(resume=True))\n"
    )
    other = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert other.returncode == 2 and "in use by another process" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1
    release_run_dirs()
    other = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert other.returncode == 0, other.stderr


def release_run_dirs() -> None:
    """Drop this process's run-folder locks (as its exit would)."""
    while bk._LOCKS:
        bk._LOCKS.popitem()[1].close()


def test_checkpoint_config_check(tmp_path):
    path, args = tmp_path / "checkpoint.pt", Args()
    bk.save_checkpoint(tmp_path, {"w": torch.ones(2)}, args)
    assert (
        bk.load_checkpoint(path, dataclasses.replace(args, threads=2, track=True))["w"].sum() == 2
    )
    with pytest.raises(bk.UsageError, match="differ from the checkpoint's.*'lr'"):
        bk.load_checkpoint(path, dataclasses.replace(args, lr=1.0))
    assert bk.load_checkpoint(path, dataclasses.replace(args, lr=1.0), unchecked={"lr"})
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(bk.UsageError, match="not a readable checkpoint"):
        bk.load_checkpoint(path, args)
    with pytest.raises(bk.UsageError, match="dataset differs"):
        bk.check_data_hash({"data_hash": "a"}, "b", path)


def test_non_finite_losses_stop_the_run():
    bk.check_finite({"loss": torch.tensor([1.0, 2.0]), "other": 3.0}, 10)
    with pytest.raises(bk.Diverged, match=r"^step 20: critic_loss is \[1.0, nan\], not finite"):
        bk.check_finite(
            {"actor_loss": torch.zeros(2), "critic_loss": torch.tensor([1, math.nan])}, 20
        )
    with pytest.raises(bk.Diverged, match="step 5: v is inf"):
        bk.check_finite({"v": math.inf}, 5)


def test_summary_is_strict_json(tmp_path):
    path = tmp_path / "summary.json"
    bk.write_summary(
        tmp_path, {"avg": math.nan, "s": [1.5, math.inf], "t": torch.tensor([math.nan])}
    )
    assert json.loads(path.read_text()) == {"avg": None, "s": [1.5, None], "t": [None]}
    assert "NaN" not in path.read_text()


@pytest.mark.slow
def test_track_mirrors_tensorboard_to_wandb_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    args = Args(track=True)
    bk.check_tracking(args)
    writer = bk.open_writer(tmp_path, args, 0)
    writer.add_scalar("losses/x", 1.0, 1)
    bk.close_writer(writer, args)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb"))
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_one_rule_for_the_same_settings():
    """changed_settings: flags that change no result are free; a flag added since counts as its
    default (or as equal); a flag that no longer exists is not compared; tuples equal lists."""
    recorded = {"lr": 0.1, "hidden": [4, 4], "threads": 1, "gone": 3}
    assert bk.changed_settings(recorded, {"lr": 0.1, "hidden": (4, 4), "threads": 2}, set()) == {}
    assert bk.changed_settings(recorded, {"lr": 0.2}, set()) == {"lr": (0.1, 0.2)}
    assert bk.changed_settings(recorded, {"lr": 0.2}, {"lr"}) == {}
    assert bk.changed_settings(recorded, {"new": 1}, set()) == {}  # not recorded: as equal
    assert bk.changed_settings(recorded, {"new": 1}, set(), {"new": 0}) == {"new": (0, 1)}
    assert bk.run_folder("out", "hopper-medium-v2", "iql", "ot", 3) == Path(
        "out/hopper-medium-v2__iql__ot__3"
    )


def test_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch):
    """ENOSPC, or torch.save's RuntimeError for a short write with nothing free: DiskFull (exit 1),
    the old file intact and no temporary left; other errors are not dressed up as a full disk."""
    import errno

    path = tmp_path / "checkpoint.pt"
    path.write_text("the last good checkpoint")

    def enospc(tmp):
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(bk.DiskFull, match=f"cannot write {path}: no space left") as e:
        bk.atomic_write(path, enospc)
    assert e.value.exit_code == 1 and path.read_text() == "the last good checkpoint"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]

    def short_write(tmp):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576")

    usage = bk.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(bk.shutil, "disk_usage", lambda p: usage._replace(free=4096))
    with pytest.raises(bk.DiskFull):
        bk.atomic_write(path, short_write)
    monkeypatch.setattr(bk.shutil, "disk_usage", lambda p: usage._replace(free=2**40))
    with pytest.raises(RuntimeError, match="enforce fail"):
        bk.atomic_write(path, short_write)


def test_a_read_only_file_system_is_one_line_not_a_full_disk(tmp_path, monkeypatch):
    """atomic_write on a read-only file system (EROFS, where disk_usage says 0 free): a one-line
    UsageError saying read-only, not DiskFull, and its cleanup's unlink (which EROFS fails too)
    raises nothing."""
    from tests import read_only

    path = tmp_path / "ro" / "checkpoint.pt"
    path.parent.mkdir()
    read_only.simulate(monkeypatch, path.parent)
    with pytest.raises(bk.UsageError, match=f"cannot write {path}: its file system is read-only"):
        bk.atomic_write(path, lambda tmp: torch.save({}, tmp))


@pytest.mark.slow
def test_a_full_disk_on_a_real_tmpfs(tmp_path):
    """iql.py's first checkpoint on a 2 MB tmpfs (needs root to mount; skipped otherwise)."""
    mount = tmp_path / "full"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:  # fmt: skip
        pytest.skip("cannot mount a tmpfs here")
    try:
        from tests.d4rl_fixtures import write_tiny_d4rl

        write_tiny_d4rl(tmp_path / "tiny.hdf5", obs_dim=11, act_dim=3)
        iql_py = str(Path(__file__).parents[1] / "iql.py")
        cmd = [sys.executable, iql_py, "--env", "hopper-medium-v2",
               "--dataset", str(tmp_path / "tiny.hdf5"), "--out", str(mount / "r"), "--steps", "40",
               "--eval-every", "20", "--eval-episodes", "1", "--eval-max-steps", "5"]  # fmt: skip
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        err = [x for x in res.stderr.replace("\r", "\n").splitlines() if x.startswith("iql.py:")]
        assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-1500:]
        assert len(err) == 1 and "no space left" in err[0] and "checkpoint.pt" in err[0]
        assert not list(mount.rglob("*.tmp"))
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


# ----- issue 43: --overwrite and links, content hashes, leftover temporaries, stacked resume -----
def learner_and_user_files(run: Path, user: Path) -> None:
    """A run folder holding every kind of file a learner writes, and a user's files and links."""
    run.mkdir(parents=True)
    for name in ("checkpoint.pt", "checkpoint.pt.sha256", "checkpoint.prev.pt",
                 "checkpoint.prev.pt.sha256", "events.out.tfevents.1.host.2.0", "replay_500.npz",
                 "eval_1000.gif", "checkpoint.pt.123.tmp", "replay_1000.npz.77.tmp"):  # fmt: skip
        (run / name).write_text("learner")
    (run / "wandb" / "run-1").mkdir(parents=True)
    (run / "wandb" / "run-1" / "x.wandb").write_text("learner")
    user.mkdir()
    (user / "thesis.tex").write_text("mine")
    (run / "notes.txt").write_text("mine")
    (run / "data").symlink_to(user)  # a link to a folder, under a name no learner writes
    (run / "summary.json").symlink_to(user / "thesis.tex")  # a link under a learner's name


def test_overwrite_refuses_a_run_folder_that_is_a_link(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("mine")
    (user / "checkpoint.pt").write_text("mine")
    run = tmp_path / "env__algo__ot__0"
    run.symlink_to(user)
    with pytest.raises(bk.UsageError, match="is a symbolic link.*remove the link") as e:
        bk.claim_run_dir(run, Args(overwrite=True))
    assert "\n" not in str(e.value)
    assert sorted(p.name for p in user.iterdir()) == ["checkpoint.pt", "thesis.tex"]
    release_run_dirs()


def test_overwrite_removes_only_the_learners_files_and_follows_no_link(tmp_path, capsys):
    run, user = tmp_path / "env__algo__ot__0", tmp_path / "mine"
    learner_and_user_files(run, user)
    bk.claim_run_dir(run, Args(overwrite=True))
    assert sorted(p.name for p in run.iterdir()) == [bk.LOCK, "data", "notes.txt"]
    assert (run / "data").is_symlink() and (user / "thesis.tex").read_text() == "mine"
    assert "note: --overwrite kept data, notes.txt in" in capsys.readouterr().err
    release_run_dirs()


def test_a_killed_writes_temporary_is_removed_and_named(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    bk.save_checkpoint(run, {"w": torch.ones(2)}, Args())
    for name in ("checkpoint.pt.4242.tmp", "summary.json.4242.tmp", "mine.1.tmp"):
        (run / name).write_text("")
    bk.claim_run_dir(run, Args(resume=True))
    names = sorted(p.name for p in run.iterdir() if not p.name.endswith(".sha256"))
    assert names == [bk.LOCK, "checkpoint.pt", "mine.1.tmp"]
    err = capsys.readouterr().err.strip()
    removed = "checkpoint.pt.4242.tmp, summary.json.4242.tmp"
    assert err == f"bookkeeping: note: removed {removed} from {run} (left by a killed write)"
    release_run_dirs()


def zero_64_bytes_inside(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))


def test_a_corrupt_but_readable_checkpoint_is_refused(tmp_path):
    path, args = tmp_path / "checkpoint.pt", Args()
    bk.save_checkpoint(tmp_path, {"w": torch.arange(4096.0)}, args)
    zero_64_bytes_inside(path)
    assert not torch.equal(torch.load(path, weights_only=True)["w"], torch.arange(4096.0))
    with pytest.raises(bk.UsageError, match="checkpoint.pt is not a readable checkpoint .corrupt: "
                       "its sha256 is not the one recorded.*--overwrite") as e:  # fmt: skip
        bk.load_checkpoint(path, args)
    assert "\n" not in str(e.value)
    assert (tmp_path / "checkpoint.pt.sha256").read_text().endswith("  checkpoint.pt\n")


def test_a_checkpoint_without_a_hash_file_is_used_with_a_note(tmp_path, capsys):
    bk.save_checkpoint(tmp_path, {"w": 1}, Args())
    (tmp_path / "checkpoint.pt.sha256").unlink()  # as written before hashes were kept
    assert bk.load_checkpoint(tmp_path / bk.CHECKPOINT, Args())["w"] == 1
    assert "has no recorded content hash" in capsys.readouterr().err


def test_a_writer_that_logs_nothing_writes_nothing(tmp_path):
    writer = bk.open_writer(tmp_path, Args(), 20)  # --resume of a finished run
    bk.close_writer(writer, Args())
    assert list(tmp_path.iterdir()) == []
    writer = bk.open_writer(tmp_path, Args(), 0)
    writer.add_scalar("losses/x", 1.0, 1)
    bk.close_writer(writer, Args())
    assert [p.name.startswith("events.out.tfevents.") for p in tmp_path.iterdir()] == [True]
