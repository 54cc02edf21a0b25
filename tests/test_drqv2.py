"""drqv2.py: the MetaWorld wrapper (horizon, action repeat, frame stack, final-step success,
upright camera), scripted demos, the episode-end relabel and first-episode scale, n-step returns,
smoke runs of both observation modes, exact resume, and clear errors; plus the online rewards of
otirl_min section 7."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import bookkeeping as bk
import drqv2
import online_data
import otirl_min as om
from tests import read_only

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(update_after=100, random_steps=50, batch_size=16, hidden_dim=32, eval_episodes=1)
TINY |= dict(log_every=250)


# ----- rewards -----
def test_episode_end_relabel_rewards_the_state_after_each_step():
    rng = np.random.default_rng(0)
    demo = rng.normal(size=(3, 39)) + 3.0
    args = drqv2.Args(reward="minDist")
    labeler = online_data.Labeler(args, [{"states": demo}])
    off = demo[1].copy()
    off[:3] += 1.0  # only transition 1's next state is away from every demo state
    next_states = np.stack([demo[0], off, demo[2]])
    r = labeler(next_states, np.zeros(3), np.zeros(3))
    feats = online_data.state_features
    d = 1 - feats(off[None])[0] @ feats(demo[1:2])[0] / (
        np.linalg.norm(feats(off[None])) * np.linalg.norm(feats(demo[1:2]))
    )
    np.testing.assert_allclose(r, [0.0, -10.0, 0.0], atol=1e-5)  # scale 10 / sum|r| = 10 / d
    assert labeler.scale == pytest.approx(10.0 / d, rel=1e-6)
    r2 = labeler(np.stack([off, off, off]), np.zeros(3), np.zeros(3))  # the first episode's scale
    np.testing.assert_allclose(r2, -10.0 * np.ones(3), rtol=1e-5)
    oracle = online_data.Labeler(drqv2.Args(reward="oracle"), [])
    assert oracle(next_states, np.array([0.0, 1.0, 1.0]), np.zeros(3)).tolist() == [0, 1, 1]


def test_dense_reward_is_metaworlds_own_unscaled():
    labeler = online_data.Labeler(drqv2.Args(reward="dense"), [])
    dense = np.array([0.5, 2.25, 9.0])
    r = labeler(np.zeros((3, 39)), np.array([0.0, 0.0, 1.0]), dense)
    assert r.dtype == np.float32 and r.tolist() == [0.5, 2.25, 9.0]
    assert labeler.scale is None and labeler.demos == []  # no labeler, no demos, no scale
    assert online_data.labeler_demos(drqv2.Args(reward="dense")) == []


def test_online_rewards_in_otirl_min():
    with pytest.raises(ValueError, match="all 0"):
        om.first_episode_scale(np.zeros(4))
    assert om.first_episode_scale(np.array([-1.0, -4.0])) == 2.0
    s = np.arange(1.0, 5.0)[:, None] * np.array([[1.0, 0.5]])
    far, near = s + np.array([[0.0, 3.0]]), s.copy()
    r = om.online_episode_rewards(s, [far, near], "minDist", "euclidean")
    np.testing.assert_allclose(r, 0.0)  # the best-matching demo is kept
    seg = om.online_labeler("segMatch", "euclidean")(s, far)
    np.testing.assert_allclose(seg, om.gaussian_smooth(om.seg_match_reward(s, far, "euclidean")))
    win = om.online_labeler("segWindow", "euclidean")(s, far)
    np.testing.assert_allclose(win, om.window_reward(s, far, 5, 1.0, 4, "euclidean"))
    with pytest.raises(ValueError, match="unknown online reward"):
        om.online_labeler("maxEnt")


# ----- replay -----
def test_nstep_returns_and_frame_stacks_by_hand():
    replay = drqv2.Replay(capacity=10, T=5, obs_shape=(1,), act_dim=1, pixels=False)
    replay.add(np.arange(6.0)[:, None], np.zeros((5, 1)), np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    obs, _, ret, disc, nxt = replay.sample(np.random.default_rng(0), 64, nstep=3, gamma=0.5)
    t = obs[:, 0].astype(int)
    assert set(t) == {0, 1, 2}  # t + 3 stays inside the episode
    np.testing.assert_allclose(ret, (t + 1) + 0.5 * (t + 2) + 0.25 * (t + 3))
    np.testing.assert_allclose(disc, 0.125)
    np.testing.assert_array_equal(nxt[:, 0], t + 3)
    pix = drqv2.Replay(capacity=4, T=2, obs_shape=(9, 84, 84), act_dim=1, pixels=True)
    frames = np.stack([np.full((3, 84, 84), k, np.uint8) for k in range(3)])
    pix.add(frames, np.zeros((2, 1)), np.zeros(2))
    stack = pix.stacked(np.array([0, 0]), np.array([0, 2]))
    assert stack.shape == (2, 9, 84, 84)
    assert [int(stack[0, c, 0, 0]) for c in (0, 3, 6)] == [0, 0, 0]  # the reset frame repeats
    assert [int(stack[1, c, 0, 0]) for c in (0, 3, 6)] == [0, 1, 2]


def test_both_updates_sample_with_the_fixed_std_not_the_exploration_schedule(monkeypatch):
    """PAPER: App. B (TemporalOT's), std 0.1 (clip 0.3) in the critic target and the actor loss,
    whatever the exploration std (0.4 at the start) is."""
    args = drqv2.resolve(drqv2.Args(batch_size=8, hidden_dim=16))
    torch.manual_seed(0)
    agent = drqv2.make_agent((39,), 4, args)
    calls, real = [], drqv2.truncated_normal

    def spy(mean, std, clip):
        calls.append((std, clip))
        return real(mean, std, clip)

    monkeypatch.setattr(drqv2, "truncated_normal", spy)
    rng = np.random.default_rng(0)
    obs, nxt = rng.normal(size=(2, 8, 39)).astype(np.float32)
    batch = (obs, rng.uniform(-1, 1, (8, 4)).astype(np.float32), np.ones(8, np.float32),
             np.full(8, 0.729, np.float32), nxt)  # fmt: skip
    drqv2.update(agent, batch, args)
    assert calls == [(0.1, 0.3), (0.1, 0.3)]  # critic target, then actor loss
    assert drqv2.exploration_std(args, 0) == 0.4  # acting keeps the schedule


def test_state_and_pixel_runs_are_tagged_apart():
    assert drqv2.algo_name(drqv2.Args()) == "drqv2"
    assert drqv2.algo_name(drqv2.Args(obs="pixels")) == "drqv2-pixels"
    assert (
        drqv2.algo_name(drqv2.Args(obs="pixels", cost_features="resnet")) == "drqv2-pixels-resnet"
    )
    # --preset cpu (hidden 256) and any other width: an experiment of its own, tagged -h<width>
    cpu = drqv2.resolve(drqv2.Args(preset="cpu"))
    assert cpu.hidden_dim == 256 and drqv2.algo_name(cpu) == "drqv2-h256"
    assert drqv2.resolve(drqv2.Args()).hidden_dim == 1024  # the paper's (Table 13)
    assert drqv2.algo_name(drqv2.Args(hidden_dim=512, preset="cpu")) == "drqv2-h512"
    chosen = drqv2.Args(preset="cpu", cost_features="state-z", metric="euclidean")
    assert drqv2.algo_name(chosen) == "drqv2-z-euclidean-h256"


def test_truncated_normal_stays_inside_and_clips_noise():
    torch.manual_seed(0)
    x = drqv2.truncated_normal(torch.full((1000, 4), 0.99), std=1.0, clip=0.3)
    assert x.max() < 1.0 and x.min() >= 0.69 - 1e-6


# ----- end to end -----
def cli(out: Path, *extra: str) -> list[str]:
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    return [sys.executable, str(ROOT / "drqv2.py"), "--out", str(out), *flags, *extra]


@pytest.mark.slow
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_smoke_runs_in_a_subprocess(obs, tmp_path):
    steps = "500" if obs == "state" else "250"
    cmd = cli(
        tmp_path,
        "--task",
        "button-press-topdown-v2",
        "--obs",
        obs,
        "--reward",
        "segMatch",
        "--steps",
        steps,
        "--eval-every",
        "250",
        "--demo-dir",
        str(tmp_path / "demos"),
    )
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "MetaWorld 3's button-press-topdown-v3" in res.stdout  # the -v2 alias, said once
    algo = "drqv2" if obs == "state" else "drqv2-pixels"
    d = tmp_path / f"button-press-topdown-v3__{algo}__segMatch__0"
    s = json.loads((d / "summary.json").read_text())
    assert s["algo"] == algo and s["steps"] == int(steps) and s["success_rate_avg4"] is not None
    assert (s["obs"], s["cost_features"]) == (obs, "state")
    assert [h["step"] for h in s["evaluations"]] == list(range(250, int(steps) + 1, 250))
    assert s["env_steps_per_second"] > 0 and s["reward_scale"] > 0 and s["replay_mb"] > 0
    assert (d / "checkpoint.pt").exists() and [p.name for p in d.glob("replay*")] == [
        f"replay_{steps}.npz"
    ]  # the older replay files are gone
    events = EventAccumulator(str(d))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"losses/critic_loss", "losses/actor_loss", "charts/SPS", "eval/success_rate"} <= tags
    assert {"eval/dense_return", "eval/labeled_return", "eval/success_steps"} <= tags
    first = s["evaluations"][0]  # the task's own progress, beside success and the training reward
    assert first["dense_return"] >= 0 and len(first["dense_returns"]) == TINY["eval_episodes"]
    assert isinstance(first["labeled_return"], float) and "mean_return" not in first
    assert len(events.Scalars("charts/SPS")) == int(steps) // TINY["log_every"]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)  # one config a folder
    assert again.returncode == 2 and "--resume" in again.stderr and "Traceback" not in again.stderr


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path, monkeypatch):
    args = drqv2.Args(
        task="button-press-topdown-v3",
        reward="segMatch",
        steps=1000,
        eval_every=500,
        out=str(tmp_path / "full"),
        demo_dir=str(tmp_path / "demos"),
        **TINY,
    )
    full = drqv2.main(args)
    real = drqv2.evaluate_and_save

    def stop_after_first(run):
        real(run)
        raise KeyboardInterrupt

    monkeypatch.setattr(drqv2, "evaluate_and_save", stop_after_first)
    cut = dataclasses.replace(args, out=str(tmp_path / "cut"))
    with pytest.raises(KeyboardInterrupt):
        drqv2.main(cut)
    monkeypatch.setattr(drqv2, "evaluate_and_save", real)
    resumed = drqv2.main(dataclasses.replace(cut, resume=True))
    assert resumed["evaluations"] == full["evaluations"]
    name = "button-press-topdown-v3__drqv2__segMatch__0"
    a, b = (
        torch.load(tmp_path / n / name / "checkpoint.pt", weights_only=True)
        for n in ("full", "cut")
    )
    for net in ("actor", "critic", "critic_target"):
        for k, v in a[net].items():
            assert torch.equal(v, b[net][k]), f"{net}.{k}"
    assert a["scale"] == b["scale"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--task", "door-close-v3"], "unknown task"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--gamma", "1.5"], "gamma"),
        (["--reward", "oracle", "--cost-features", "resnet"], "oracle"),
        (["--reward", "oracle", "--metric", "euclidean"], "not --reward oracle"),
        (["--reward", "dense", "--cost-features", "state-z"], "not --reward dense's"),
        (["--std-steps", "0"], "--std-steps must be >= 1"),
        (["--std-start", "nan"], "--std-start must be"),
        (["--std-end", "-0.1"], "--std-end must be"),
        (["--std-clip", "nan"], "--std-clip must be"),
        (["--update-std", "nan"], "--update-std must be"),
        (["--lr", "inf"], "--lr must be"),
        (["--nstep", "64"], "--nstep must be <= 63"),
        (["--device", "tpu"], "--device tpu is not usable"),
        (["--device", "cuda"] if not torch.cuda.is_available() else ["--seed", "-1"], "is"),
        (["--out", "FILE"], "is a file, not a folder"),
        (["--demo-dir", "FILE/demos"], "is a file, not a folder"),
    ],
)
def test_clear_errors(flags, message, monkeypatch, capsys, tmp_path):
    """Every flag is checked before any work (nothing is written): one line, exit code 2."""
    (tmp_path / "FILE").write_text("")
    flags = [str(tmp_path / f) if f.startswith("FILE") else f for f in flags]
    out, demos = str(tmp_path / "out"), str(tmp_path / "demos")
    argv = ["drqv2.py", "--out", out, "--demo-dir", demos, "--steps", "1", *flags]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err
    assert len(err.splitlines()) == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]


@pytest.mark.parametrize(
    "task, suggested",
    [("button-press-topdwn-v3", "did you mean button-press-topdown-v3? "),
     ("stick-psh-v2", "did you mean stick-push-v3 or push-v3? "),  # a -v2 name's typo: its -v3
     ("door-close-v3", "did you mean door-open-v3 or door-lock-v3? ")],
)  # fmt: skip
def test_a_task_typo_suggests_the_closest_tasks(task, suggested, monkeypatch, capsys, tmp_path):
    """As iql.py's dataset ids (offline_data.dataset_info): difflib's closest names, in one line."""
    argv = ["drqv2.py", "--out", str(tmp_path / "out"), "--task", task]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"drqv2.py: error: unknown task {task!r}; {suggested}choose one of ")
    assert list(tmp_path.iterdir()) == []


def osmesa_installed() -> bool:
    """libOSMesa loads (as PyOpenGL loads it), found without drqv2's own check."""
    import ctypes

    for name in ["libOSMesa.so", *(f"libOSMesa.so.{i}" for i in range(10))]:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            pass
    return False


@pytest.mark.slow
@pytest.mark.skipif(osmesa_installed(), reason="libOSMesa is installed: osmesa renders here")
def test_osmesa_without_its_library_is_one_line_before_any_work(tmp_path):
    """--obs pixels under MUJOCO_GL=osmesa without libOSMesa: PyOpenGL's NullFunctionError, then
    AttributeErrors from the half-built contexts, before; now one line naming the library."""
    cmd = cli(tmp_path / "out", "--obs", "pixels", "--reward", "oracle", "--steps", "1")
    env = {**os.environ, "MUJOCO_GL": "osmesa", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    err = res.stderr.strip()
    assert res.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("drqv2.py: error: MUJOCO_GL=osmesa needs libOSMesa, which is not ")
    assert "apt install libosmesa6" in err and "glfw" in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "gl, found, message",
    [("osmesa", {"EGL"}, "needs libOSMesa, which is not installed here (Debian/Ubuntu: apt "
      "install libosmesa6); use MUJOCO_GL=egl (its libEGL is installed) or glfw (a display)"),
     ("egl", set(), "needs libEGL, which is not installed here (Debian/Ubuntu: apt install "
      "libegl1); no headless GL library is installed here: MUJOCO_GL=glfw needs a display"),
     ("glx", {"EGL", "OSMesa"}, "cannot render frames: gymnasium's MuJoCo renderer takes egl or "
      "osmesa (headless) or glfw (a display)")],
)  # fmt: skip
def test_a_mujoco_gl_that_cannot_render_is_one_line(gl, found, message, monkeypatch, capsys,
                                                    tmp_path):  # fmt: skip
    """Frames need a MUJOCO_GL that gymnasium takes and whose library is installed (simulated)."""
    monkeypatch.setenv("MUJOCO_GL", gl)
    monkeypatch.setattr(online_data, "gl_library_found", lambda name: name in found)
    monkeypatch.setattr(drqv2, "MetaWorld", None)  # no env is made
    out = str(tmp_path / "out")
    argv = ["drqv2.py", "--out", out, "--obs", "pixels", "--reward", "oracle", "--steps", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and err == f"drqv2.py: error: MUJOCO_GL={gl} {message}"
    assert list(tmp_path.iterdir()) == []


def test_a_read_only_demo_dir_is_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    """The demos to cache in a read-only --demo-dir (simulated): an OSError traceback after
    collecting them before; now one line naming the place, before the run folder is made."""
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only.simulate(monkeypatch, ro)
    argv = ["drqv2.py", "--out", str(tmp_path / "out"), "--demo-dir", str(ro / "demos")]
    monkeypatch.setattr(sys, "argv", [*argv, "--steps", "1"])
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err == (
        f"drqv2.py: error: --demo-dir {ro / 'demos'}: cannot write in {ro} (a read-only file "
        "system); give another --demo-dir\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ro"]


@pytest.mark.slow
@pytest.mark.skipif(not read_only.can_mount(), reason="needs unshare -m and mount (root)")
def test_a_read_only_mount_as_demo_dir_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    cmd = cli(tmp_path / "out", "--demo-dir", str(ro), "--steps", "1")
    res = read_only.run_on_mount(ro, cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and res.stderr == (
        f"drqv2.py: error: --demo-dir {ro}: cannot write in {ro} (a read-only file system); "
        "give another --demo-dir\n"
    )


RUN = "button-press-topdown-v3__drqv2__segMatch__0"


def tiny_args(tmp_path, name: str, **kw) -> drqv2.Args:
    kw = dict(steps=1000, eval_every=500, out=str(tmp_path / name), **TINY) | kw
    return drqv2.Args(reward="segMatch", demo_dir=str(tmp_path / "demos"), **kw)


@pytest.mark.slow
def test_a_kill_between_replay_and_checkpoint_resumes_exactly(tmp_path, monkeypatch):
    """The second save is killed after the replay file is written, before checkpoint.pt: the
    resume takes the older pair (the checkpoint names its replay file) and ends as the full run."""
    full = drqv2.main(tiny_args(tmp_path, "full"))
    real, saves = torch.save, []

    def killed_at_second_checkpoint(obj, path, *a, **kw):
        if Path(path).name.startswith("checkpoint.pt"):
            saves.append(path)
            if len(saves) == 2:
                raise KeyboardInterrupt
        return real(obj, path, *a, **kw)

    monkeypatch.setattr(torch, "save", killed_at_second_checkpoint)
    cut = tiny_args(tmp_path, "cut")
    with pytest.raises(KeyboardInterrupt):
        drqv2.main(cut)
    monkeypatch.setattr(torch, "save", real)
    resumed = drqv2.main(dataclasses.replace(cut, resume=True))
    assert resumed["evaluations"] == full["evaluations"]
    a, b = (
        torch.load(tmp_path / n / RUN / "checkpoint.pt", weights_only=True) for n in ("full", "cut")
    )
    assert a["progress"]["last_losses"] == b["progress"]["last_losses"]
    for k, v in a["critic"].items():
        assert torch.equal(v, b["critic"][k]), k


@pytest.mark.slow
def test_resume_refuses_other_demos_and_an_old_checkpoint(tmp_path, monkeypatch):
    args = tiny_args(tmp_path, "run", steps=500)
    drqv2.main(args)
    other = tmp_path / "other"
    other.mkdir()
    (demo,) = (tmp_path / "demos").glob("*.npz")
    with np.load(demo) as z:
        arrays = {k: z[k] + (k == "0_states") for k in z.files if k != "meta"}
    np.savez(other / demo.name, **arrays)
    again = dataclasses.replace(args, resume=True, demo_dir=str(other))
    with pytest.raises(bk.UsageError, match="the demos differ from"):  # other demos
        drqv2.main(again)
    ckpt_path = tmp_path / "run" / RUN / "checkpoint.pt"
    ckpt = torch.load(ckpt_path, weights_only=True)
    del ckpt["replay"], ckpt["replay_sha256"]  # as drqv2.py wrote it before the replay file was
    torch.save(ckpt, ckpt_path)  # versioned (and before content hashes were kept)
    (ckpt_path.parent / "checkpoint.pt.sha256").unlink()
    with pytest.raises(bk.UsageError, match="before the replay file was versioned"):
        drqv2.main(dataclasses.replace(again, demo_dir=args.demo_dir))
    ckpt["replay"] = "replay_500.npz"
    torch.save(ckpt, ckpt_path)
    replay = tmp_path / "run" / RUN / "replay_500.npz"
    with np.load(replay) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(replay, **arrays | {"obs": arrays["obs"][:, :3]})  # mis-shaped: obs (n, 3, 39)
    with pytest.raises(bk.UsageError, match=r"replay_500.npz: obs has shape .* expected"):
        drqv2.main(dataclasses.replace(again, demo_dir=args.demo_dir))
    replay.write_bytes(b"truncated")
    with pytest.raises(bk.UsageError, match="replay_500.npz is not a readable replay buffer"):
        drqv2.main(dataclasses.replace(again, demo_dir=args.demo_dir))


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 500-step run (one evaluation) and its demos, copied by the tests below."""
    base = tmp_path_factory.mktemp("finished")
    drqv2.main(tiny_args(base, "run", steps=500))
    return base


def copy_of(finished: Path, tmp_path: Path) -> tuple[drqv2.Args, Path]:
    shutil.copytree(finished, tmp_path, dirs_exist_ok=True, symlinks=True)
    return tiny_args(tmp_path, "run", steps=500, resume=True), tmp_path / "run" / RUN


@pytest.mark.slow
def test_resume_of_a_finished_run_writes_nothing(finished, tmp_path):
    args, folder = copy_of(finished, tmp_path)
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.iterdir()}
    again = drqv2.main(args)
    assert again["steps"] == 500 and len(again["evaluations"]) == 1
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.iterdir()} == before


@pytest.mark.slow
def test_resume_refuses_a_replay_file_of_other_content(finished, tmp_path):
    """Actions set to 5.0, shapes kept: a replay file the checkpoint's content hash refuses."""
    args, folder = copy_of(finished, tmp_path)
    replay = folder / "replay_500.npz"
    with np.load(replay) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(replay, **arrays | {"act": np.full_like(arrays["act"], 5.0)})
    with pytest.raises(bk.UsageError, match=r"replay_500.npz is not a readable replay buffer .*"
                       r"\(corrupt: .*--overwrite") as e:  # fmt: skip
        drqv2.main(args)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_a_diverging_run_stops_naming_the_step_and_the_loss(tmp_path, monkeypatch):
    real = drqv2.update

    def diverged(agent, batch, args):
        return real(agent, batch, args) | {"critic_loss": torch.tensor(float("nan"))}

    monkeypatch.setattr(drqv2, "update", diverged)
    with pytest.raises(bk.Diverged, match=r"step \d+: critic_loss is nan"):
        drqv2.main(tiny_args(tmp_path, "nan", steps=500))
    assert not (tmp_path / "nan" / RUN / "summary.json").exists()
