"""make_dataset.py: tiny D4RL-layout datasets from the shipped hopper policies (fast, CPU only)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import bookkeeping as bk
import make_dataset as md
from tests import read_only

ROOT = Path(__file__).resolve().parents[1]
N = 3000  # transitions per tiny build
MANIFEST = md.load_manifest(md.POLICY_DIR, "hopper")


def build(tmp_path, env="hopper-medium-local", size=N, seed=0, name=None):
    out = tmp_path / (name or f"{env}-{seed}.hdf5")
    return md.build(md.BuildArgs(env=env, size=size, seed=seed, num_envs=4, out=str(out)))


def read(path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        keys = []
        f.visit(lambda k: keys.append(k) if isinstance(f[k], h5py.Dataset) else None)
        return {k: f[k][()] for k in keys} | {"meta": dict(f["metadata"].attrs)}


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    path = build(tmp_path_factory.mktemp("ds"))
    return path, read(path)


def test_layout_keys_dtypes_shapes(medium):
    _, d = medium
    floats = ["observations", "actions", "rewards", "next_observations", "infos/qpos", "infos/qvel"]
    assert set(d) == {*floats, "terminals", "timeouts", "meta"}
    shapes = {"observations": (N, 11), "actions": (N, 3), "rewards": (N,), "infos/qpos": (N, 6)}
    shapes |= {"next_observations": (N, 11), "infos/qvel": (N, 6)}
    for k, shape in shapes.items():
        assert d[k].dtype == np.float32 and d[k].shape == shape, k
    assert d["terminals"].dtype == bool and d["timeouts"].dtype == bool
    assert d["terminals"].shape == d["timeouts"].shape == (N,)
    meta = d["meta"]
    assert meta["env_id"] == "hopper-medium-local" and meta["gym_env"] == "Hopper-v5"
    assert meta["policy_sha256"] == MANIFEST["medium"]["sha256"] and meta["size"] == N
    assert meta["seed"] == 0 and np.isfinite(meta["return_mean"])


def test_flags_and_continuity(medium):
    _, d = medium
    term, tout = d["terminals"], d["timeouts"]
    assert not (term & tout).any()
    ends = np.flatnonzero(term | tout)
    assert ends[-1] == N - 1  # the cut last episode is closed by a timeout
    lengths = np.diff(np.r_[-1, ends])
    assert lengths.max() <= 1000
    # a timeout exactly at the 1000th step of an episode, unless it terminated, or where a
    # sub-env's stream ends (4 streams of N / 4 steps: their partial last episodes are kept)
    stream_end = np.isin(ends, np.arange(N // 4 - 1, N, N // 4))
    np.testing.assert_array_equal(tout[ends], (lengths == 1000) | stream_end & ~term[ends])
    inside = np.ones(N, bool)
    inside[ends] = False
    np.testing.assert_array_equal(
        d["next_observations"][:-1][inside[:-1]], d["observations"][1:][inside[:-1]]
    )
    # the MuJoCo state belongs to the observation: hopper obs = qpos[1:] ++ clip(qvel, -10, 10)
    np.testing.assert_allclose(d["observations"][:, :5], d["infos/qpos"][:, 1:], atol=1e-6)
    np.testing.assert_allclose(
        d["observations"][:, 5:], np.clip(d["infos/qvel"], -10, 10), atol=1e-6
    )


def test_medium_return_in_recorded_range():
    rec, expert = MANIFEST["medium"], MANIFEST["expert"]
    assert rec["return_mean"] < 0.75 * expert["return_mean"]  # medium is clearly below expert
    actor = md.load_actor(md.POLICY_DIR / rec["file"], rec["sha256"])
    returns = md.evaluate(actor, "Hopper-v5", episodes=3, seed=10_000)  # 3 of the 10 eval seeds
    lo, hi = 0.5 * rec["return_mean"], min(1.5 * rec["return_mean"], 0.9 * expert["return_mean"])
    assert lo <= returns.mean() <= hi, (returns, rec)


@pytest.mark.slow
def test_byte_identical_rebuild(tmp_path, medium):
    path, _ = medium
    again = build(tmp_path, name="again.hdf5")
    assert again.read_bytes() == path.read_bytes()
    other = build(tmp_path, seed=1)
    assert other.read_bytes() != path.read_bytes()


def test_medium_replay_and_random(tmp_path):
    d = read(build(tmp_path, "hopper-medium-replay-local", size=2000))
    assert len(d["rewards"]) == 2000 and d["timeouts"][-1]
    with np.load(md.POLICY_DIR / MANIFEST["medium_replay_buffer"]["file"]) as z:
        np.testing.assert_array_equal(d["observations"], z["observations"][:2000])  # the prefix
    assert d["meta"]["policy_sha256"] == MANIFEST["medium_replay_buffer"]["sha256"]
    r = read(build(tmp_path, "hopper-random-local", size=500))
    assert len(r["rewards"]) == 500 and np.abs(r["actions"]).max() <= 1


def test_loads_through_the_data_module(medium):
    import offline_data

    path, d = medium
    q = offline_data.load_dataset("hopper-medium-local", path=str(path))
    expected = N - 1 - int(d["timeouts"][:-1].sum())  # D4RL: drop timeouts and the last sample
    assert len(q["rewards"]) == len(q["observations"]) == expected
    assert q["traj_bounds"][-1] == expected


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown local dataset id"):
        md.build(md.BuildArgs(env="hopper-mediocre-local"))
    with pytest.raises(FileNotFoundError, match="not found"):
        md.load_actor(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        md.load_actor(bad)
    torch.save({"net.0.weight": torch.zeros(3, 3)}, bad)  # loads, but is not an actor
    with pytest.raises(ValueError, match="corrupt"):
        md.load_actor(bad)
    good = (md.POLICY_DIR / MANIFEST["medium"]["file"]).read_bytes()
    bad.write_bytes(good[:-10] + b"0123456789")  # flipped bytes: caught by the manifest hash
    with pytest.raises(ValueError, match="sha256"):
        md.load_actor(bad, MANIFEST["medium"]["sha256"])
    with pytest.raises(FileNotFoundError, match="train"):
        md.load_manifest(tmp_path, "hopper")


def test_rollout_keeps_every_stream_step_and_partial_episodes():
    """Each sub-env runs ceil(size / num_envs) steps and all of them are kept (no bias towards
    short episodes from dropping the ones still running); partial ends are timeouts."""
    actor = md.load_actor(md.POLICY_DIR / MANIFEST["expert"]["file"])
    d = md.rollout("Hopper-v5", actor, size=1000, seed=0, num_envs=3)  # 334 steps per stream
    assert len(d["rewards"]) == 1000
    for end in (333, 667, 999):  # expert episodes last ~1000 steps: all three streams are cut
        assert d["timeouts"][end] == 1 and d["terminals"][end] == 0
    assert d["timeouts"].sum() == 3 and d["terminals"].sum() == 0
    first = md.rollout("Hopper-v5", None, size=10, seed=0, num_envs=1)
    np.testing.assert_array_equal(first["observations"][1:], first["next_observations"][:-1])


@pytest.mark.parametrize("size", [0, -5])
def test_sizes_below_one_are_refused(tmp_path, size):
    for env in ("hopper-random-local", "hopper-medium-replay-local"):
        with pytest.raises(bk.UsageError, match="--size must be >= 1"):
            build(tmp_path, env, size=size)
    with pytest.raises(ValueError, match="medium-replay buffer holds"):
        build(tmp_path, "hopper-medium-replay-local", size=10**9)


def test_resumed_training_closes_the_interrupted_episode(tmp_path):
    """A run cut mid-episode and resumed: the cut row is a timeout, so the loader splits there;
    a save killed between log.json and train_state.pt leaves no row the state lacks."""
    common = dict(env="Hopper-v5", total_steps=120, learning_starts=10_000, eval_every=10_000,
                  eval_episodes=1, hidden=16, out_dir=str(tmp_path))  # fmt: skip
    md.train(md.TrainArgs(**common, time_budget_min=1e-9))  # stops after its first step
    buf = {k: np.load(tmp_path / f"buffer_{k}.npy") for k in ("terminals", "timeouts")}
    assert buf["terminals"][0] == 0 and buf["timeouts"][0] == 0  # the episode was running
    log = json.loads((tmp_path / "log.json").read_text())  # a kill after log.json, before the
    log["checkpoints"].append(log["checkpoints"][0] | {"step": 60})  # state: a row the state lacks
    (tmp_path / "log.json").write_text(json.dumps(log))
    md.train(md.TrainArgs(**common))  # resumes at step 1 and runs to 120
    buf = {k: np.load(tmp_path / f"buffer_{k}.npy") for k in ("terminals", "timeouts")}
    assert buf["timeouts"][0] == 1
    log = json.loads((tmp_path / "log.json").read_text())
    assert [r["step"] for r in log["resumed"]] == [1]  # the export lists the resumed command too
    assert [r["step"] for r in log["checkpoints"]] == [1, 120]  # the killed save's row is dropped
    ended = {"terminals": np.array([0.0, 1.0]), "timeouts": np.zeros(2)}
    md.close_interrupted_episode(ended, 2)  # the episode had terminated: nothing to flag
    assert ended["timeouts"].tolist() == [0.0, 0.0]


@pytest.mark.slow
def test_export_writes_the_manifest_row(tmp_path):
    """export: medium/expert actors with their hashes, both kinds of returns, the commands."""
    run = tmp_path / "run"
    md.train(md.TrainArgs(env="Hopper-v5", total_steps=90, learning_starts=30, eval_every=30,
                          eval_episodes=2, hidden=16, out_dir=str(run)))  # fmt: skip
    md.export(md.ExportArgs(run_dir=str(run), policy_dir=str(tmp_path / "policies")))
    row = md.load_manifest(tmp_path / "policies", "hopper")
    assert row["train_steps"] == 90 and row["expert"]["step"] == 90
    assert row["commands"][0] == (
        "python make_dataset.py train --env Hopper-v5 --total-steps 90 --learning-starts 30 "
        f"--hidden 16 --eval-every 30 --eval-episodes 2 --out-dir {run}"
    )
    assert row["commands"][1] == f"python make_dataset.py export --run-dir {run}"
    for name in ("medium", "expert"):
        actor = md.load_actor(tmp_path / "policies" / row[name]["file"], row[name]["sha256"])
        assert row[name] | md.policy_returns(actor, "Hopper-v5") == row[name]  # reproducible
        assert row[name]["stochastic_return_mean"] != row[name]["deterministic_return_mean"]
    assert row["medium_replay_buffer"]["size"] == row["medium"]["step"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (dict(num_envs=0), "--num-envs must be >= 1"),
        (dict(num_envs=-3), "--num-envs must be >= 1"),
        (dict(seed=-1), r"--seed must be in \[0, 2\*\*32\)"),
    ],
)
@pytest.mark.parametrize("env", ["hopper-random-local", "hopper-medium-replay-local"])
def test_out_of_range_build_flags_are_refused_before_any_work(tmp_path, env, flags, message):
    args = md.BuildArgs(env=env, size=100, out=str(tmp_path / "x.hdf5"), **flags)
    with pytest.raises(bk.UsageError, match=f"^{message}"):
        md.build(args)
    assert list(tmp_path.iterdir()) == []


def test_out_of_range_train_flags_are_refused_before_any_work(tmp_path):
    common = dict(env="Hopper-v5", total_steps=10, out_dir=str(tmp_path / "run"))
    for flags, message in [
        (dict(eval_every=0), "--eval-every must be >= 1, got 0"),
        (dict(batch_size=0), "--batch-size must be >= 1"),
        (dict(tau=float("nan")), r"--tau must be in \(0, 1\], got nan"),
        (dict(total_steps=0), "--total-steps must be >= 1"),
    ]:
        with pytest.raises(bk.UsageError, match=message):
            md.train(md.TrainArgs(**common | flags))
    assert not (tmp_path / "run").exists()


def test_usage_errors_are_one_line_with_exit_code_2(tmp_path, capsys):
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "file").write_text("")
    for argv, message in [
        (["--num-envs", "0"], "--num-envs must be >= 1 sub-envs, got 0"),
        (["--out", str(folder)], f"--out {folder} is a folder; give a file"),
        (["--out", str(tmp_path / "file" / "x.hdf5")], f"{tmp_path / 'file'} is a file"),
    ]:
        with pytest.raises(SystemExit) as e:
            md.cli(["--env", "hopper-medium-replay-local", *argv])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("make_dataset.py: error: ") and message in err, err
        assert err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder"]
    assert list(folder.iterdir()) == []  # nothing written, no temporary file left behind


def test_an_unknown_env_to_train_on_is_one_line_and_creates_nothing(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        md.cli(["train", "--env", "NotAnEnv-v5", "--out-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "NotAnEnv" in err
    assert not (tmp_path / "run").exists()


def test_an_existing_file_is_not_replaced_without_overwrite(tmp_path, monkeypatch):
    notes = tmp_path / "notes.txt"
    notes.write_text("a user's file")
    args = md.BuildArgs(env="hopper-medium-replay-local", size=100, out=str(notes))
    with pytest.raises(ValueError, match="notes.txt exists: replace it with --overwrite"):
        md.build(args)
    assert notes.read_text() == "a user's file"
    md.build(dataclasses.replace(args, overwrite=True))
    assert h5py.is_hdf5(notes)


def test_a_cached_local_set_that_is_not_the_recipes_is_refused(tmp_path, monkeypatch):
    """A --size 100 build over the cached file: a learner no longer trains on it unawares."""
    import offline_data

    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    md.build(md.BuildArgs(env="hopper-medium-replay-local", size=100))
    cached = tmp_path / "hopper-medium-replay-local.hdf5"
    with pytest.raises(ValueError, match=r"is not hopper-medium-replay-local as its recipe builds "
                       r"it \(size 100 \(file\) vs 140000 \(recipe\)\).*--overwrite"):  # fmt: skip
        offline_data.load_dataset("hopper-medium-replay-local")
    assert (
        len(offline_data.load_dataset("hopper-medium-replay-local", str(cached))["rewards"]) == 99
    )
    md.build(md.BuildArgs(env="hopper-medium-replay-local", overwrite=True))  # the recipe's again
    assert len(offline_data.load_dataset("hopper-medium-replay-local")["rewards"]) > 100_000


def test_temporary_files_are_per_process_and_never_left_behind(tmp_path):
    other = tmp_path / "log.tmp"  # another writer's temporary file (the old fixed name)
    other.write_text("theirs")
    md.write_json(tmp_path / "log.json", {"a": 1})
    assert json.loads((tmp_path / "log.json").read_text()) == {"a": 1}
    assert other.read_text() == "theirs"
    data = md.rollout("Hopper-v5", None, size=10, seed=0, num_envs=1)
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(OSError):  # the final rename onto a folder fails
        md.write_hdf5(folder, data, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "log.json", "log.tmp"]


def test_a_read_only_out_is_one_line_before_the_rollouts(tmp_path, monkeypatch, capsys):
    """A read-only --out (simulated): an OSError traceback after the rollouts before (EROFS read
    as a full disk, then the cleanup's unlink failing too); now one line, before any work."""
    ro = tmp_path / "ro"
    ro.mkdir()
    rollouts = []
    real_rollout = md.rollout
    monkeypatch.setattr(md, "rollout", lambda *a: rollouts.append(a) or real_rollout(*a))
    read_only.simulate(monkeypatch, ro)
    out = ro / "sub" / "x.hdf5"
    with pytest.raises(SystemExit) as e:
        md.cli(
            ["--env", "hopper-random-local", "--size", "50", "--num-envs", "1", "--out", str(out)]
        )
    err = capsys.readouterr().err
    assert (
        e.value.code == 2
        and rollouts == []
        and err
        == (
            f"make_dataset.py: error: --out {out}: cannot write in {ro} (a read-only file system); "
            "give another --out\n"
        )
    )


def test_a_file_system_made_read_only_before_the_write_is_one_line(tmp_path, monkeypatch):
    """Read-only by the time the file is written (remounted so, say): not a full disk, and not
    the OSError of atomic_write's cleanup (an unlink on a read-only mount fails too)."""
    data = md.rollout("Hopper-v5", None, size=10, seed=0, num_envs=1)
    read_only.simulate(monkeypatch, tmp_path)
    with pytest.raises(ValueError, match=r"cannot write .*x.hdf5: its file system is read-only; "):
        md.write_hdf5(tmp_path / "x.hdf5", data, {})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.skipif(not read_only.can_mount(), reason="needs unshare -m and mount (root)")
def test_a_read_only_mount_as_out_is_one_line(tmp_path):
    """The same on a real read-only tmpfs (1 MiB, which bookkeeping.no_space read as full)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    cmd = [sys.executable, str(ROOT / "make_dataset.py"), "--env", "hopper-random-local"]
    cmd += ["--size", "50", "--num-envs", "1", "--out", str(ro / "x.hdf5")]
    res = read_only.run_on_mount(ro, cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and res.stderr == (
        f"make_dataset.py: error: --out {ro / 'x.hdf5'}: cannot write in {ro} (a read-only file "
        "system); give another --out\n"
    )
