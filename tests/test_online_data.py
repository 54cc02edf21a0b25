"""online_data.py: the MetaWorld wrapper (horizon, action repeat, frame stack, final-step success,
upright camera, seeding, task names), episodes and evaluation, the scripted demos and their cache
(a corrupt file is refused naming it), .npz files, the ResNet-50 features' requirements."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import drqv2
import online_data

ROOT = Path(__file__).resolve().parents[1]


def load(args: drqv2.Args) -> list[dict]:
    return online_data.load_demos(args.task, args.n_demos, args.demo_seed, args.demo_dir, False)


# ----- environment -----
def test_horizon_action_repeat_and_observations():
    env = online_data.MetaWorld("button-press-topdown-v3", pixels=True)
    obs, state = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8 and state.shape == (39,)
    assert np.array_equal(obs[:3], obs[6:])  # the reset frame fills the stack
    steps, done = 0, False
    while not done:
        obs, state, success, done, final = env.step(np.array([1.0, 0.0, -1.0, 0.0]))  # arm moves
        steps += 1
    assert steps == online_data.agent_horizon("button-press-topdown-v3") == 63 and env.t == 125
    assert online_data.agent_horizon("basketball-v3") == 88
    assert obs.shape == (9, 84, 84) and not np.array_equal(obs[:3], obs[6:])
    env.close()


def test_success_counts_only_at_the_final_step():
    env = online_data.MetaWorld("door-open-v3", pixels=False)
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
    env = online_data.MetaWorld("basketball-v3", pixels=False)
    goal_x = np.array([env.reset(seed)[1][36] for seed in range(40)])
    assert np.abs(goal_x).max() <= 0.025 and np.ptp(goal_x) > 0.02  # narrowed, still random
    assert env.env.goal_space.low[0] == -0.025 and env.env.goal_space.high[0] == 0.025
    env.close()
    other = online_data.MetaWorld("door-open-v3", pixels=False)  # the other tasks keep their ranges
    assert other.env._random_reset_space.low.tolist() == [0.0, 0.85, 0.15]
    other.close()


def test_corner_cameras_are_flipped_upright():
    env = online_data.MetaWorld("door-open-v3", pixels=True)  # corner3
    env.reset(seed=0)
    raw = env.renderers[84].render("rgb_array")
    assert env.flip and np.array_equal(env.frame(), raw[::-1].transpose(2, 0, 1))
    env.close()


# ----- demos and rewards -----
@pytest.mark.parametrize("task", ["button-press-topdown-v3", "window-open-v3"])
def test_scripted_demos_are_successful_seeded_and_cached(task, tmp_path):
    args = drqv2.resolve(drqv2.Args(task=task, demo_dir=str(tmp_path)))
    demos = load(args)
    assert len(demos) == 2 and demos[0]["states"].shape == (63, 39)
    assert not np.array_equal(demos[0]["states"], demos[1]["states"])  # two different episodes
    cached = list(tmp_path.glob("*.npz"))
    assert len(cached) == 1
    with np.load(cached[0]) as z:
        assert json.loads(str(z["meta"]))["metaworld"] == "3.1.1"
    again = load(args)
    assert all(np.array_equal(a["states"], b["states"]) for a, b in zip(demos, again, strict=True))


@pytest.mark.slow
def test_demos_are_the_same_for_every_training_seed(tmp_path):
    """PAPER App. B.2: the demos are fixed per task; --demo-seed, not --seed, picks them."""

    def demos(name, **kw):
        args = drqv2.Args(task="button-press-topdown-v3", demo_dir=str(tmp_path / name), **kw)
        return [d["states"] for d in load(drqv2.resolve(args))]

    seed0, seed3 = demos("a", seed=0), demos("b", seed=3)  # collected afresh twice
    assert all(np.array_equal(a, b) for a, b in zip(seed0, seed3, strict=True))
    other = demos("c", seed=0, demo_seed=1)
    assert not np.array_equal(other[0], seed0[0])


def test_resnet_features_need_torchvision_and_weights_on_disk():
    try:
        online_data.ResNetFeatures()
    except ValueError as e:
        assert "torchvision" in str(e) or "weights" in str(e)


def test_v2_names_are_aliases_and_unknown_tasks_are_refused(capsys):
    assert online_data.v3_task("door-open-v2") == "door-open-v3"
    assert "MetaWorld 3's door-open-v3" in capsys.readouterr().out
    assert online_data.v3_task("door-open-v3") == "door-open-v3"
    with pytest.raises(ValueError, match="unknown task 'door-close-v3'"):
        online_data.v3_task("door-close-v3")


def test_run_episode_records_the_episode_and_evaluate_its_successes():
    """run_episode: T + 1 observations, T actions, next states and success flags, the policy
    asked with the steps taken so far; evaluate: the final-step success and the successful steps
    per episode, each episode seeded from (seed, step, episode)."""
    env, calls = online_data.MetaWorld("button-press-topdown-v3", pixels=False), []

    def policy(obs, t):
        calls.append(t)
        return np.full(4, 0.5, np.float32)

    ep = online_data.run_episode(env, policy, seed=3)
    T = online_data.agent_horizon("button-press-topdown-v3")
    assert calls == list(range(T)) and ep["obs"].shape == (T + 1, 39) and ep["act"].shape == (T, 4)
    assert ep["next"].shape == (T, 39) and ep["succ"].shape == (T,)
    np.testing.assert_array_equal(ep["obs"][1:], ep["next"].astype(np.float32))  # obs = state
    assert ep["success"] == bool(ep["succ"][-1])
    again = online_data.run_episode(env, lambda obs, t: np.full(4, 0.5, np.float32), seed=3)
    np.testing.assert_array_equal(again["obs"], ep["obs"])
    assert online_data.seed_of(0, 5) == int(np.random.SeedSequence([0, 5]).generate_state(1)[0])
    assert ep["dense"].shape == (T,) and np.all(ep["dense"] >= 0)  # MetaWorld's own reward
    result = online_data.evaluate(env, lambda obs, t: np.zeros(4, np.float32), 2, 0, 100)
    assert (result["success_rate"], result["success_steps"]) == (0.0, 0.0)  # the arm stays put
    assert result["dense_return"] == np.mean(result["dense_returns"]) > 0  # near, not at, the goal
    assert "labeled_return" not in result
    ones = lambda next_states, succ, dense: np.ones(len(succ))  # noqa: E731
    still = lambda obs, t: np.zeros(4, np.float32)  # noqa: E731
    labeled = online_data.evaluate(env, still, 2, 0, 100, labeler=ones)
    assert labeled["labeled_return"] == T and labeled["dense_return"] == result["dense_return"]
    reference = {"random": result["dense_return"] - 10.0, "expert": result["dense_return"] + 30.0}
    scaled = online_data.evaluate(env, lambda obs, t: np.zeros(4, np.float32), 2, 0, 100,
                                  reference=reference)  # fmt: skip
    assert scaled["progress"] == pytest.approx(25.0)  # 10 of the 40 from random to the expert
    env.close()


@pytest.mark.slow
def test_progress_scale_is_random_to_the_scripted_expert(tmp_path):
    """dense_reference: the scripted expert's and a uniform-random policy's mean dense return over
    REFERENCE_EPISODES evaluation-like episodes, seeded by the demo seed alone, cached beside the
    demos; progress puts a dense return on that 0-100 scale."""
    task = "button-press-topdown-v3"
    ref = online_data.dense_reference(task, 0, str(tmp_path))
    assert ref["episodes"] == online_data.REFERENCE_EPISODES >= 10
    assert ref["expert"] > 5 * ref["random"] > 0  # the expert presses the button; random does not
    assert online_data.task_progress(ref["random"], ref) == 0.0
    assert online_data.task_progress(ref["expert"], ref) == pytest.approx(100.0)
    cached = tmp_path / f"{task}__seed0__dense_reference.json"
    assert json.loads(cached.read_text()) == ref  # computed once ...
    assert online_data.dense_reference(task, 0, str(tmp_path / "again")) == ref  # ... the same
    cached.write_text(json.dumps(ref | {"expert": ref["random"] - 1}))
    with pytest.raises(ValueError, match="must be finite and above random.*computed again"):
        online_data.dense_reference(task, 0, str(tmp_path))
    cached.write_text("{not json")
    with pytest.raises(ValueError, match="is not a dense-return reference"):
        online_data.dense_reference(task, 0, str(tmp_path))


def test_an_unreadable_npz_is_refused_naming_it(tmp_path):
    path = tmp_path / "x.npz"
    online_data.save_npz(path, {"a": np.arange(3)})
    assert online_data.load_npz(path, "thing", "fix it")["a"].tolist() == [0, 1, 2]
    path.write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"x.npz is not a readable thing \(.*\); fix it"):
        online_data.load_npz(path, "thing", "fix it")
    with pytest.raises(ValueError, match="missing.npz is not a readable thing"):
        online_data.load_npz(tmp_path / "missing.npz", "thing", "fix it")


def test_an_episode_depends_on_its_seed_only():
    """MetaWorld ignores reset(seed=...) and draws positions from np.random unless seeded: the
    wrapper seeds the env itself, so an episode does not depend on what ran before it."""

    def states(env, seed):
        env.reset(seed)
        rng = np.random.default_rng(0)
        return np.array([env.step(rng.uniform(-1, 1, 4))[1] for _ in range(10)])

    used = online_data.MetaWorld("push-v3", pixels=False)
    states(used, 5)
    np.random.seed(3)  # noqa: NPY002
    fresh = online_data.MetaWorld("push-v3", pixels=False)
    np.testing.assert_array_equal(states(used, 7), states(fresh, 7))
    assert not np.array_equal(states(fresh, 7)[0], states(fresh, 8)[0])
    used.close()
    fresh.close()


# ----- a demo cache that is not valid: one line naming the file and how to rebuild it -----
def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _rewrite(path, change):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


CORRUPT = {
    "truncated": _truncate,
    "not a zip": lambda p: p.write_text("not an npz"),
    "empty": lambda p: p.write_bytes(b""),
    "missing key": lambda p: _rewrite(p, lambda a: a.pop("1_states")),
    "wrong shape": lambda p: _rewrite(p, lambda a: a.update({"0_states": a["0_states"][:10]})),
    "pickled": lambda p: _rewrite(p, lambda a: a.update({"0_actions": np.array([{}] * 3)})),
    "NaN": lambda p: _rewrite(p, lambda a: a["0_states"].__setitem__((0, 0), np.nan)),
    "text": lambda p: _rewrite(p, lambda a: a.update({"1_states": np.array(["x"] * 63)})),
}


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    load(drqv2.resolve(drqv2.Args(demo_dir=str(d))))
    return next(d.glob("*.npz"))


@pytest.mark.parametrize("kind", list(CORRUPT))
def test_a_corrupt_demo_file_is_refused_naming_it(kind, demo_file, tmp_path, monkeypatch, capsys):
    path = tmp_path / "demos" / demo_file.name
    path.parent.mkdir()
    path.write_bytes(demo_file.read_bytes())
    CORRUPT[kind](path)
    out, demos = tmp_path / "out", str(tmp_path / "demos")
    monkeypatch.setattr(sys, "argv", ["drqv2.py", "--out", str(out), "--demo-dir", demos])
    with pytest.raises(SystemExit) as exit_info:
        drqv2.cli()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "Traceback" not in err and len(err.splitlines()) == 1
    assert str(path) in err and "delete it and it is collected again" in err


def test_a_deleted_demo_file_is_collected_again(demo_file, tmp_path):
    args = drqv2.resolve(drqv2.Args(demo_dir=str(tmp_path)))
    (tmp_path / demo_file.name).write_text("junk")
    with pytest.raises(ValueError, match="delete it"):
        load(args)
    (tmp_path / demo_file.name).unlink()
    again = load(args)
    with np.load(demo_file) as z:
        assert np.array_equal(again[0]["states"], z["0_states"])


@pytest.mark.slow
def test_online_data_runs_without_the_learner():
    code = "import sys, online_data; assert not {'drqv2', 'bookkeeping'} & set(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_standardized_states_use_the_demos_spread_with_a_floor():
    """state-z: (x - the demos' mean) / max(the demos' std, Z_STD_FLOOR), goal zeroed first; a
    dimension constant in the demos is divided by the floor, not by 0."""
    rng = np.random.default_rng(0)
    demos = [rng.normal(size=(20, 39)), rng.normal(size=(30, 39))]
    for d in demos:
        d[:, 5] = 0.3  # constant in every demo
    z = online_data.StandardizedStates(demos)
    both = online_data.state_features(np.concatenate(demos))
    np.testing.assert_allclose(z.mean, both.mean(0))
    assert z.std[5] == online_data.Z_STD_FLOOR and np.isfinite(z(demos[0])).all()
    np.testing.assert_allclose(z(np.concatenate(demos))[:, 0].std(), 1.0)
    assert np.all(z(demos[0])[:, online_data.GOAL_DIMS] == 0)  # the goal carries no cost
