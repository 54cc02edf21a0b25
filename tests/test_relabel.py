"""The relabeling pipeline (otirl_min section 6): experts, squashing, scaling, report, checks."""

import math

import numpy as np
import pytest

import otirl_min as om


def tiny_dataset():
    """Two 2-step trajectories in 2-d: the expert e = (x, y) (true return 2) and one other."""
    obs = np.array([[1, 0], [0, 1], [1, 1], [1, 1]], dtype=np.float32)
    return {
        "observations": obs,
        "rewards": np.array([1.0, 1.0, 0.0, 0.0], dtype=np.float32),
        "traj_bounds": np.array([0, 2, 4]),
    }


C = 1 - 1 / math.sqrt(2)  # cosine distance between (1, 1) and (1, 0) or (0, 1)


@pytest.mark.parametrize("reward", ["ot", "temporalOT"])
def test_relabel_ot_squash_and_scale_by_hand(reward):
    # The expert against itself: plan = diag(1/2), r = 0 -> 5 exp(0) = 5 per step, return 10.
    # (1, 1) is at distance C of both expert states: plan uniform 1/4, r_i = -C/2, T r_i = -C,
    # squashed 5 exp(5 T r / S) = 5 exp(-2.5 C) with S = 2; scale = 1000 / (10 - 10 exp(-2.5 C)).
    # TemporalOT (k_c = 3, clamped at the end): its context cost is C too; the band covers all.
    r, stats = om.relabel(tiny_dataset(), reward, "mujoco", verbose=False)
    other = 5 * math.exp(-2.5 * C)
    scale = 1000 / (10 - 2 * other)
    np.testing.assert_allclose(r, np.array([5, 5, other, other]) * scale, rtol=1e-5)
    assert stats["scale"] == pytest.approx(scale) and stats["bias"] == 0
    assert stats["expert_indices"] == [0] and stats["expert_lengths"] == [2]
    assert stats["expert_returns"] == [2.0] and stats["spearman"] == pytest.approx(1.0)
    # AntMaze: beta = 1 without /S -> 5 exp(-C); bias -2.
    r, stats = om.relabel(tiny_dataset(), reward, "antmaze", verbose=False)
    other = 5 * math.exp(-C)
    scale = 1000 / (10 - 2 * other)
    np.testing.assert_allclose(r, np.array([5, 5, other, other]) * scale - 2, rtol=1e-5)


@pytest.mark.parametrize("reward", ["segMatch", "minDist"])
def test_relabel_exp_squash_by_hand(reward):
    # exp(r): the expert gets exp(0) = 1 per step; (1, 1) gets exp(-C) with either labeler.
    d = tiny_dataset()
    r, stats = om.relabel(d, reward, "mujoco", verbose=False)
    scale = 1000 / (2 - 2 * math.exp(-C))
    np.testing.assert_allclose(r, np.array([1, 1, math.exp(-C), math.exp(-C)]) * scale, rtol=1e-5)
    assert r.dtype == np.float32 and stats["labeling_seconds"] >= 0
    # Reversed expert states: Seg-match sees distance 1 per step, Min-Dist sees 0.
    d["observations"] = np.array([[1, 0], [0, 1], [0, 1], [1, 0]], dtype=np.float32)
    d["rewards"] = np.array([1.0, 1.0, 0.0, 0.1], dtype=np.float32)
    r, _ = om.relabel(d, reward, "mujoco", verbose=False)
    if reward == "segMatch":
        scale = 1000 / (2 - 2 * math.exp(-1))
        np.testing.assert_allclose(
            r, np.array([1, 1, math.exp(-1), math.exp(-1)]) * scale, rtol=1e-5
        )
    else:
        np.testing.assert_allclose(r, np.ones(4), rtol=1e-6)  # equal returns: scale 1


def test_oracle_scaling():
    d = tiny_dataset()
    d["rewards"] = np.array([3.0, 1.0, 0.5, 0.5], dtype=np.float32)
    r, stats = om.relabel(d, "oracle", "mujoco", verbose=False)
    np.testing.assert_allclose(r, d["rewards"] * 1000 / (4 - 1), rtol=1e-6)
    assert stats["spearman"] == pytest.approx(1.0) and stats["expert_indices"] == []
    assert stats["spearman_per_step"] == pytest.approx(1.0)
    r, _ = om.relabel(d, "oracle", "antmaze", verbose=False)
    np.testing.assert_allclose(r, d["rewards"] - 1)  # OTR: AntMaze scale 1, bias -1


def test_select_experts_top_k_and_antmaze_rule():
    # returns 5, 3, 1; first xy at distance 10, 0.1, 1 from the origin.
    obs = np.zeros((6, 29), dtype=np.float32)
    obs[[0, 2, 4], :2] = [[10, 0], [0, 0.1], [1, 0]]
    d = {
        "observations": obs,
        "rewards": np.array([2.5, 2.5, 1.5, 1.5, 0.5, 0.5], dtype=np.float32),
        "traj_bounds": np.array([0, 2, 4, 6]),
    }
    assert om.select_experts(d, "mujoco", 2).tolist() == [0, 1]
    # AntMaze: return / (1e-4 + |xy|) = 0.5, ~30, ~1 -> trajectory 1, then 2, then 0.
    assert om.select_experts(d, "antmaze", 3).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="n_experts"):
        om.select_experts(d, "mujoco", 4)


def test_relabel_multi_expert_matches_best_expert_rewards():
    rng = np.random.default_rng(0)
    lengths = [7, 5, 9, 6, 8]
    obs = rng.normal(size=(sum(lengths), 3)).astype(np.float32)
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    d = {"observations": obs, "rewards": rng.uniform(size=len(obs)).astype(np.float32)}
    d["traj_bounds"] = bounds
    idx = om.select_experts(d, "mujoco", 3)
    experts = [obs[bounds[k] : bounds[k + 1]] for k in idx]
    for reward in ("minDist", "segMatch"):  # minDist takes the batched path
        r, stats = om.relabel(d, reward, "mujoco", n_experts=3, verbose=False)
        ref = np.concatenate(
            [
                om.best_expert_rewards(obs[lo:hi], experts, om.LABELERS[reward], np.exp)
                for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
            ]
        )
        np.testing.assert_allclose(r, ref * stats["scale"], rtol=1e-5)


def test_relabel_bad_input_and_printout(capsys):
    d = tiny_dataset()
    with pytest.raises(ValueError, match="unknown reward 'OT'"):
        om.relabel(d, "OT", "mujoco")
    om.relabel(d, "segMatch", "mujoco")
    out = capsys.readouterr().out
    assert "labeled in" in out and "length 2, true return 2.0" in out and "Spearman rho" in out
    d["traj_bounds"] = np.array([0, 3])
    with pytest.raises(ValueError, match="traj_bounds"):
        om.relabel(d, "segMatch", "mujoco")


def test_relabel_reports_spread_correlation_and_sinkhorn_error(capsys):
    d = tiny_dataset()
    r, stats = om.relabel(d, "oracle", "mujoco")
    assert stats["pearson_per_step"] == pytest.approx(1.0)
    assert stats["reward_std"] == pytest.approx(float(r.std()), rel=1e-5)
    assert "Pearson r(per-step relabeled, true)" in capsys.readouterr().out
    _, stats = om.relabel(d, "ot", "mujoco")
    assert 0 <= stats["sinkhorn_error"] < 1e-6  # a 2 x 2 problem converges at once
    assert "largest Sinkhorn column-marginal error" in capsys.readouterr().out
    _, stats = om.relabel(d, "segMatch", "mujoco", verbose=False)
    assert stats["sinkhorn_error"] == 0.0


def test_relabel_warns_once_when_sinkhorn_has_not_converged(monkeypatch):
    monkeypatch.setattr(om, "SINKHORN_WARN_ERROR", -1.0)  # any error is "too large"
    with pytest.warns(RuntimeWarning, match="Sinkhorn did not converge") as record:
        om.relabel(tiny_dataset(), "temporalOT", "mujoco", verbose=False)
    assert len(record) == 1


def test_relabel_rejects_bad_bounds_and_domain():
    d = tiny_dataset()
    d["traj_bounds"] = np.array([0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="integer"):
        om.relabel(d, "segMatch", "mujoco")
    d = tiny_dataset()
    with pytest.raises(ValueError, match="unknown domain"):
        om.relabel(d, "segMatch", "locomotion")


@pytest.mark.parametrize("key", ["traj_bounds", "rewards", "observations"])
def test_relabel_names_a_missing_key_and_what_it_holds(key):
    d = tiny_dataset()
    del d[key]
    with pytest.raises(ValueError, match=f"no '{key}': relabel needs the") as e:
        om.relabel(d, "segMatch", "mujoco", verbose=False)
    if key == "traj_bounds":
        assert "trajectory starts, then N" in str(e.value)


@pytest.mark.parametrize("reward", ["oracle", "segMatch", "ot"])
def test_relabel_refuses_rewards_of_another_length_than_the_observations(reward):
    """39 rewards for 40 observations: labeled silently (or numpy's concatenate error) before."""
    rng = np.random.default_rng(0)
    d = {"observations": rng.normal(size=(40, 3)), "rewards": np.ones(39),
         "traj_bounds": np.array([0, 20, 40])}  # fmt: skip
    with pytest.raises(ValueError, match=r"rewards \(39,\) and observations \(40, 3\) differ"):
        om.relabel(d, reward, "mujoco", verbose=False)
    d["rewards"], d["observations"] = np.ones(40), rng.normal(size=40)
    with pytest.raises(ValueError, match=r"observations must be \(N, S\), got shape \(40,\)"):
        om.relabel(d, reward, "mujoco", verbose=False)


@pytest.mark.slow
def test_otirl_min_imports_nothing_of_the_project():
    import subprocess
    import sys

    code = (
        "import sys, otirl_min; print(sorted({'offline_data', 'iql', 'torch'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _walk_dataset(n_traj=6, T=30, d=5, seed=0):
    """Random-walk trajectories of uneven length, the true reward a per-trajectory speed."""
    rng = np.random.default_rng(seed)
    lengths = T + rng.integers(-5, 6, size=n_traj)
    obs = np.concatenate([1.0 + np.cumsum(rng.normal(0, 0.1, (n, d)), 0) for n in lengths])
    speed = np.repeat(rng.uniform(size=n_traj), lengths)
    bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return {"observations": obs.astype(np.float32), "rewards": speed, "traj_bounds": bounds}


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["ot", "minDist"])  # per trajectory; Min-Dist's blocked pass
def test_relabel_in_two_processes_gives_the_rewards_of_one(reward):
    """workers (a speed lever, benchmarks/README.md): each process labels a contiguous share of
    the trajectories; the rewards, errors and iterations are those of one process."""
    d = _walk_dataset()
    one, s1 = om.relabel(d, reward, "mujoco", n_experts=2, verbose=False)
    two, s2 = om.relabel(d, reward, "mujoco", n_experts=2, verbose=False, workers=2)
    np.testing.assert_allclose(two, one, rtol=1e-12)
    assert s1["sinkhorn_iterations"] == s2["sinkhorn_iterations"]
    assert s1["sinkhorn_error"] == pytest.approx(s2["sinkhorn_error"], rel=1e-9)
    with pytest.raises(ValueError, match="workers"):
        om.relabel(d, reward, "mujoco", workers=0)


def test_relabel_stopped_at_a_tolerance_reports_its_iterations(capsys):
    """sinkhorn_tol (opt-in): each plan stops at the tolerance, the report counts the iterations,
    and the rewards are those of ot_reward run that long (the default: 100 iterations each)."""
    d = _walk_dataset()
    bounds, obs = d["traj_bounds"], d["observations"]
    _, stats = om.relabel(d, "ot", "mujoco", n_experts=2)
    assert stats["sinkhorn_iterations"] == [100, 100, 100]
    assert "iterations min 100, median 100, max 100" in capsys.readouterr().out
    r, stats = om.relabel(d, "ot", "mujoco", n_experts=1, sinkhorn_tol=0.05, verbose=False)
    lo, _, hi = stats["sinkhorn_iterations"]
    assert 10 <= lo <= hi < 100 and stats["sinkhorn_error"] < 0.05
    expert = obs[bounds[stats["expert_indices"][0]] : bounds[stats["expert_indices"][0] + 1]]
    for k in range(len(bounds) - 1):
        s = obs[bounds[k] : bounds[k + 1]]
        _, _, iters = om.ot_reward(s, expert, tol=0.05, return_error=True)
        raw = om.ot_reward(s, expert, n_iters=iters)
        expected = 5 * np.exp(5 * len(s) * raw / obs.shape[1]) * stats["scale"]
        np.testing.assert_allclose(r[bounds[k] : bounds[k + 1]], expected, rtol=1e-5)
