"""plot_labelers.py and the otirl_min functions it draws: plans, segments and matched indices."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import otirl_min as om
import plot_labelers as pl

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def pair():
    rng = np.random.default_rng(0)
    return rng.normal(size=(12, 5)), rng.normal(size=(30, 5))


# ----- what the labelers match, on hand-made trajectories -----
def test_ot_plan_is_the_plan_of_ot_reward(pair):
    states, expert = pair
    P, C = om.ot_plan(states, expert)
    np.testing.assert_allclose(P.sum(axis=1), np.full(12, 1 / 12), rtol=1e-12)  # agent marginal
    np.testing.assert_allclose(P.sum(axis=0), np.full(30, 1 / 30), atol=1e-3)
    np.testing.assert_array_equal(C, om.cost_matrix(states, expert))
    np.testing.assert_array_equal(-(P * C).sum(axis=1), om.ot_reward(states, expert))


def test_temporal_ot_plan_lives_on_the_band(pair):
    states, expert = pair
    P, C = om.temporal_ot_plan(states, expert, mask_width=2)
    band = om.band_mask(12, 30, 2)
    assert (P[~band] == 0).all() and (P[band] > 0).all()
    np.testing.assert_allclose(P.sum(axis=1), np.full(12, 1 / 12), rtol=1e-12)
    np.testing.assert_array_equal(C, om.context_cost(om.cost_matrix(states, expert), 3))
    r = om.temporal_ot_reward(states, expert, mask_width=2)
    np.testing.assert_array_equal(-(P * C).sum(axis=1), r)


@pytest.mark.parametrize("metric", om.METRICS)
def test_min_dist_index_is_the_argmin_of_the_cost_row(pair, metric):
    states, expert = pair
    C = om.cost_matrix(states, expert, metric)
    index = om.matched_expert_index(states, expert, metric)
    np.testing.assert_array_equal(index, C.argmin(axis=1))
    r = om.min_dist_reward(states, expert, metric)
    np.testing.assert_allclose(-C[np.arange(12), index], r, atol=1e-12)


@pytest.mark.parametrize("metric", om.METRICS)
def test_seg_match_index_lies_in_its_segment_and_gives_its_reward(pair, metric):
    states, expert = pair
    bounds = om.segment_bounds(12, 30)  # 30 = 2 * 12 + 6: six segments of 3, then six of 2
    np.testing.assert_array_equal(np.diff(bounds, axis=1)[:, 0], [3] * 6 + [2] * 6)
    index = om.matched_expert_index(states, expert, metric, bounds=bounds)
    assert ((bounds[:, 0] <= index) & (index < bounds[:, 1])).all()
    C = om.cost_matrix(states, expert, metric)
    r = om.seg_match_reward(states, expert, metric)
    np.testing.assert_allclose(-C[np.arange(12), index], r, atol=1e-12)
    with pytest.raises(ValueError, match=r"bounds must be \(12, 2\)"):
        om.matched_expert_index(states, expert, metric, bounds=bounds[:5])


def test_a_trajectory_equal_to_the_expert_matches_the_diagonal(pair):
    _, expert = pair
    diagonal = np.arange(len(expert))
    for bounds in (None, om.segment_bounds(30, 30)):
        np.testing.assert_array_equal(
            om.matched_expert_index(expert, expert, bounds=bounds), diagonal
        )
    for P, _ in (om.ot_plan(expert, expert), om.temporal_ot_plan(expert, expert)):
        np.testing.assert_array_equal(P.argmax(axis=1), diagonal)
        assert np.trace(P) > 0.99  # (nearly) all the mass on the diagonal


def test_default_episode_is_a_median_return_long_trajectory():
    lengths = np.array([10, 400, 300, 1000, 5, 260, 250])
    returns = np.array([5.0, 200.0, 100.0, 3000.0, 1.0, 150.0, 120.0])
    # expert #3 (1000 steps): candidates are #1, #2, #5, #6 (>= 250 steps), by return 2, 6, 5, 1
    assert pl.default_episode(lengths, returns, expert_index=3) == 5
    assert pl.default_episode(np.array([7]), np.array([1.0]), expert_index=0) == 0


def test_zscore_and_correlations_of_a_constant_reward():
    np.testing.assert_array_equal(pl.zscore(np.full(5, 1.0) - 1e-17 * np.arange(5)), np.zeros(5))
    assert np.isnan(pl.correlations(np.ones(5), np.arange(5.0))).all()
    np.testing.assert_allclose(pl.correlations(np.arange(5.0) ** 3, np.arange(5.0))[1], 1.0)


# ----- the script, end to end on a tiny hopper-medium-replay-local -----
@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    import make_dataset as md

    out = tmp_path_factory.mktemp("d4rl") / "hopper-medium-replay-local.hdf5"
    return md.build(md.BuildArgs(env="hopper-medium-replay-local", size=3000, out=str(out)))


@pytest.mark.slow
def test_the_figure_is_written_and_the_same_bytes_on_rerun(tiny_dataset, tmp_path, capsys):
    args = ["--dataset", str(tiny_dataset), "--out", str(tmp_path / "a" / "fig.png")]
    first = pl.main(args)
    assert first.exists() and first.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert all(f"{pl.TITLES[name]:>11}: Pearson" in printed for name in pl.LABELERS)
    second = pl.main(["--dataset", str(tiny_dataset), "--out", str(tmp_path / "b.png")])
    assert second.read_bytes() == first.read_bytes()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["fig.png"]  # no temp file left


def test_the_expert_against_itself(tiny_dataset):
    import offline_data

    data = offline_data.load_dataset("hopper-medium-replay-local", str(tiny_dataset))
    expert_index = int(om.select_experts(data, "mujoco")[0])
    ex = pl.load_example("hopper-medium-replay-local", str(tiny_dataset), expert_index)
    assert ex.expert_index == expert_index and np.array_equal(ex.states, ex.expert)
    matched = pl.matches(ex, "cosine")
    diagonal = np.arange(len(ex.expert))
    np.testing.assert_array_equal(matched["segMatch"]["index"], diagonal)
    rewards = pl.relabel_rewards(ex, "cosine")
    np.testing.assert_allclose(rewards["segMatch"], 1.0)  # exp(-0): the expert's own states


@pytest.mark.slow
def test_an_episode_out_of_range_is_one_line_and_exit_code_2(tiny_dataset, tmp_path):
    out = tmp_path / "never.png"
    cmd = [sys.executable, "plot_labelers.py", "--dataset", str(tiny_dataset), "--out", str(out)]
    result = subprocess.run(
        [*cmd, "--episode", "100000"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.returncode == 2 and not out.exists()
    assert result.stderr.count("\n") == 1 and "--episode 100000 is out of range" in result.stderr
