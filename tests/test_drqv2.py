"""drqv2.py: the MetaWorld wrapper (horizon, action repeat, frame stack, final-step success,
upright camera), scripted demos, the episode-end relabel and first-episode scale, n-step returns,
smoke runs of both observation modes, exact resume, and clear errors; plus the online rewards of
otirl_min section 7."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import drqv2
import otirl_min as om

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(update_after=100, random_steps=50, batch_size=16, hidden_dim=32, eval_episodes=1)
TINY |= dict(log_every=250)


# ----- environment -----
def test_horizon_action_repeat_and_observations():
    env = drqv2.MetaWorld("button-press-topdown-v3", pixels=True)
    obs, state = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8 and state.shape == (39,)
    assert np.array_equal(obs[:3], obs[6:])  # the reset frame fills the stack
    steps, done = 0, False
    while not done:
        obs, state, success, done, final = env.step(np.array([1.0, 0.0, -1.0, 0.0]))  # arm moves
        steps += 1
    assert steps == drqv2.agent_horizon("button-press-topdown-v3") == 63 and env.t == 125
    assert drqv2.agent_horizon("basketball-v3") == 88
    assert obs.shape == (9, 84, 84) and not np.array_equal(obs[:3], obs[6:])
    env.close()


def test_success_counts_only_at_the_final_step():
    env = drqv2.MetaWorld("door-open-v3", pixels=False)
    env.reset(seed=0)
    flags = iter([1.0] * 124 + [0.0])  # successful until the last raw step
    env.env.step = lambda a: (np.zeros(39), 0.0, False, False, {"success": next(flags)})
    results = [env.step(np.zeros(4)) for _ in range(63)]
    assert [r[3] for r in results].count(True) == 1 and results[-1][3]
    assert results[-2][2] == 1.0 and results[-1][2] == 0.0  # the sparse oracle reward
    assert results[-1][4] is False  # success = the flag at the final step
    env.close()


def test_basketball_draws_temporalots_goal_range():
    """TemporalOT's basketball-v3 puts the basket at x in [-0.025, 0.025] (MetaWorld 3.1: ±0.1)."""
    env = drqv2.MetaWorld("basketball-v3", pixels=False)
    goal_x = np.array([env.reset(seed)[1][36] for seed in range(40)])
    assert np.abs(goal_x).max() <= 0.025 and np.ptp(goal_x) > 0.02  # narrowed, still random
    assert env.env.goal_space.low[0] == -0.025 and env.env.goal_space.high[0] == 0.025
    env.close()
    other = drqv2.MetaWorld("door-open-v3", pixels=False)  # the other tasks keep their ranges
    assert other.env._random_reset_space.low.tolist() == [0.0, 0.85, 0.15]
    other.close()


def test_corner_cameras_are_flipped_upright():
    env = drqv2.MetaWorld("door-open-v3", pixels=True)  # corner3
    env.reset(seed=0)
    raw = env.renderers[84].render("rgb_array")
    assert env.flip and np.array_equal(env.frame(), raw[::-1].transpose(2, 0, 1))
    env.close()


# ----- demos and rewards -----
@pytest.mark.parametrize("task", ["button-press-topdown-v3", "window-open-v3"])
def test_scripted_demos_are_successful_seeded_and_cached(task, tmp_path):
    args = drqv2.resolve(drqv2.Args(task=task, demo_dir=str(tmp_path)))
    demos = drqv2.load_demos(args)
    assert len(demos) == 2 and demos[0]["states"].shape == (63, 39)
    assert not np.array_equal(demos[0]["states"], demos[1]["states"])  # two different episodes
    cached = list(tmp_path.glob("*.npz"))
    assert len(cached) == 1
    with np.load(cached[0]) as z:
        assert json.loads(str(z["meta"]))["metaworld"] == "3.1.1"
    again = drqv2.load_demos(args)
    assert all(np.array_equal(a["states"], b["states"]) for a, b in zip(demos, again, strict=True))


def test_demos_are_the_same_for_every_training_seed(tmp_path):
    """PAPER App. B.2: the demos are fixed per task; --demo-seed, not --seed, picks them."""

    def demos(name, **kw):
        args = drqv2.Args(task="button-press-topdown-v3", demo_dir=str(tmp_path / name), **kw)
        return [d["states"] for d in drqv2.load_demos(drqv2.resolve(args))]

    seed0, seed3 = demos("a", seed=0), demos("b", seed=3)  # collected afresh twice
    assert all(np.array_equal(a, b) for a, b in zip(seed0, seed3, strict=True))
    other = demos("c", seed=0, demo_seed=1)
    assert not np.array_equal(other[0], seed0[0])


def test_episode_end_relabel_rewards_the_state_after_each_step():
    rng = np.random.default_rng(0)
    demo = rng.normal(size=(3, 39)) + 3.0
    args = drqv2.Args(reward="minDist")
    labeler = drqv2.Labeler(args, [{"states": demo}])
    off = demo[1].copy()
    off[:3] += 1.0  # only transition 1's next state is away from every demo state
    next_states = np.stack([demo[0], off, demo[2]])
    r = labeler(next_states, np.zeros(3))
    feats = drqv2.state_features
    d = 1 - feats(off[None])[0] @ feats(demo[1:2])[0] / (
        np.linalg.norm(feats(off[None])) * np.linalg.norm(feats(demo[1:2]))
    )
    np.testing.assert_allclose(r, [0.0, -10.0, 0.0], atol=1e-5)  # scale 10 / sum|r| = 10 / d
    assert labeler.scale == pytest.approx(10.0 / d, rel=1e-6)
    r2 = labeler(np.stack([off, off, off]), np.zeros(3))  # the scale stays the first episode's
    np.testing.assert_allclose(r2, -10.0 * np.ones(3), rtol=1e-5)
    oracle = drqv2.Labeler(drqv2.Args(reward="oracle"), [])
    assert oracle(next_states, np.array([0.0, 1.0, 1.0])).tolist() == [0.0, 1.0, 1.0]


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
    """PAPER/TemporalOT: std 0.1 (clip 0.3) in the critic target and the actor loss, whatever the
    exploration std (0.4 at the start) is."""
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


def test_truncated_normal_stays_inside_and_clips_noise():
    torch.manual_seed(0)
    x = drqv2.truncated_normal(torch.full((1000, 4), 0.99), std=1.0, clip=0.3)
    assert x.max() < 1.0 and x.min() >= 0.69 - 1e-6


# ----- end to end -----
def cli(out: Path, *extra: str) -> list[str]:
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    return [sys.executable, str(ROOT / "drqv2.py"), "--out", str(out), *flags, *extra]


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
    assert (d / "checkpoint.pt").exists() and (d / "replay.npz").exists()
    events = EventAccumulator(str(d))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"losses/critic_loss", "losses/actor_loss", "charts/SPS", "eval/success_rate"} <= tags
    assert len(events.Scalars("charts/SPS")) == int(steps) // TINY["log_every"]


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
    ],
)
def test_clear_errors(flags, message, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["drqv2.py", *flags])
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err


def test_resnet_features_need_torchvision_and_weights_on_disk():
    try:
        drqv2.ResNetFeatures()
    except drqv2.UsageError as e:
        assert "torchvision" in str(e) or "weights" in str(e)


def test_an_episode_depends_on_its_seed_only():
    """MetaWorld ignores reset(seed=...) and draws positions from np.random unless seeded: the
    wrapper seeds the env itself, so an episode does not depend on what ran before it."""

    def states(env, seed):
        env.reset(seed)
        rng = np.random.default_rng(0)
        return np.array([env.step(rng.uniform(-1, 1, 4))[1] for _ in range(10)])

    used = drqv2.MetaWorld("push-v3", pixels=False)
    states(used, 5)
    np.random.seed(3)  # noqa: NPY002
    fresh = drqv2.MetaWorld("push-v3", pixels=False)
    np.testing.assert_array_equal(states(used, 7), states(fresh, 7))
    assert not np.array_equal(states(fresh, 7)[0], states(fresh, 8)[0])
    used.close()
    fresh.close()
