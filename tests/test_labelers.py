"""Reward labelers of otirl_min: hand-computed cases, invariants and cross-checks against POT."""

import numpy as np
import ot  # POT, test-only dependency
import pytest

import otirl_min as om

S2 = 1.0 / np.sqrt(2.0)


def _random(n, m, d=5, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.normal(size=(m, d))


# ----- costs -----
def test_cost_matrix_hand_computed():
    x, y = np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(om.cost_matrix(x, y), [[0.0, 1 - S2], [1.0, 1 - S2]], atol=1e-12)
    np.testing.assert_allclose(
        om.cost_matrix(x, y, "euclidean"), [[0.0, 1.0], [np.sqrt(2.0), 1.0]], atol=1e-12
    )


def test_cosine_is_scale_invariant_and_euclidean_is_not():
    x, y = _random(6, 7)
    np.testing.assert_allclose(om.cost_matrix(3.0 * x, y), om.cost_matrix(x, y), atol=1e-12)
    assert not np.allclose(
        om.cost_matrix(3.0 * x, y, "euclidean"), om.cost_matrix(x, y, "euclidean")
    )
    C = om.cost_matrix(x, -x)  # opposite directions: cosine distance 2
    assert C.min() >= 0.0 and C.max() <= 2.0 and np.allclose(np.diag(C), 2.0)


# ----- Sinkhorn -----
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sinkhorn_marginals_and_pot_at_convergence(seed):
    x, y = _random(30, 40, seed=seed)
    C = om.cost_matrix(x, y)
    P = om.sinkhorn(C, epsilon=0.05, n_iters=5000, tol=1e-12)
    np.testing.assert_allclose(P.sum(1), np.full(30, 1 / 30), atol=1e-6)
    np.testing.assert_allclose(P.sum(0), np.full(40, 1 / 40), atol=1e-6)
    Q = ot.sinkhorn(
        np.full(30, 1 / 30), np.full(40, 1 / 40), C, reg=0.05, method="sinkhorn_log",
        numItermax=5000, stopThr=1e-13,
    )  # fmt: skip
    np.testing.assert_allclose(P, Q, atol=1e-9)


def test_sinkhorn_same_iterates_as_pot_after_100_iterations():
    # POT, OTT and TemporalOT all update the column scaling first, then the rows: the same
    # iterations, so the plans agree before convergence too (OTR's budget is 100 iterations).
    x, y = _random(50, 60, seed=3)
    C = om.cost_matrix(x, y)
    P = om.sinkhorn(C, epsilon=0.01, n_iters=100)
    Q = ot.sinkhorn(
        np.full(50, 1 / 50), np.full(60, 1 / 60), C, reg=0.01, method="sinkhorn_log",
        numItermax=100, stopThr=0.0,
    )  # fmt: skip
    np.testing.assert_allclose(P, Q, atol=1e-14)
    np.testing.assert_allclose(P.sum(1), 1 / 50, atol=1e-15)  # rows are exact after every step


def test_sinkhorn_stable_at_small_epsilon():
    x, y = _random(30, 40, seed=4)
    C = om.cost_matrix(x, y)  # cosine costs up to 2: exp(-2/1e-3) underflows a plain kernel
    P = om.sinkhorn(C, epsilon=1e-3, n_iters=50000, tol=1e-8)
    assert np.isfinite(P).all() and (P >= 0).all()
    np.testing.assert_allclose(P.sum(1), 1 / 30, atol=1e-6)
    np.testing.assert_allclose(P.sum(0), 1 / 40, atol=1e-6)


def test_sinkhorn_mask_gets_no_mass_and_custom_marginals():
    x, y = _random(8, 8, seed=5)
    mask = om.band_mask(8, 8, 1)
    a = 1 / 8 + 0.01 * np.array([1, -1] * 4)  # feasible on the band (unlike far-off masses)
    P = om.sinkhorn(om.cost_matrix(x, y), 0.05, 5000, a=a, mask=mask, tol=1e-12)
    assert (P[~mask] == 0.0).all()
    np.testing.assert_allclose(P.sum(1), a, atol=1e-10)
    np.testing.assert_allclose(P.sum(0), 1 / 8, atol=1e-6)


def test_sinkhorn_batched_equals_one_by_one():
    C = np.stack([om.cost_matrix(*_random(20, 25, seed=s)) for s in range(3)])
    P = om.sinkhorn(C, 0.01, 100)
    for k in range(3):
        np.testing.assert_allclose(P[k], om.sinkhorn(C[k], 0.01, 100), atol=1e-15)


# ----- OT and TemporalOT -----
def test_ot_reward_two_by_two_closed_form():
    # C = [[0, 1], [1, 0]]: the plan is K / (2 (1 + k)) with k = exp(-1/eps), so
    # r_i = -k / (2 (1 + k)).
    s = np.array([[0.0], [1.0]])
    k = np.exp(-1.0 / 0.5)
    r = om.ot_reward(s, s, metric="euclidean", epsilon=0.5, n_iters=200)
    np.testing.assert_allclose(r, [-k / (2 * (1 + k))] * 2, atol=1e-12)


def test_ot_reward_single_state_is_mean_cost():
    x, y = _random(1, 9, seed=6)
    np.testing.assert_allclose(om.ot_reward(x, y), [-om.cost_matrix(x, y).mean()], atol=1e-12)


def test_context_cost_hand_computed():
    C = np.arange(9.0).reshape(3, 3)
    Ct = om.context_cost(C, 2)  # (C_ij + C_{min(i+1,2), min(j+1,2)}) / 2
    assert Ct[0, 0] == 2.0 and Ct[2, 2] == 8.0 and Ct[0, 2] == 3.5 and Ct[2, 0] == 6.5
    np.testing.assert_array_equal(om.context_cost(C, 1), C)


def test_band_mask_square_and_rectangular():
    np.testing.assert_array_equal(
        om.band_mask(4, 4, 1), np.abs(np.subtract.outer(range(4), range(4))) <= 1
    )
    # T_e / T = 3 > 2 k_m + 1: the overlap pairs keep every expert state reachable.
    expected = np.zeros((2, 6), bool)
    expected[0, :3] = expected[1, 3:] = True
    np.testing.assert_array_equal(om.band_mask(2, 6, 0), expected)
    m = om.band_mask(7, 3, 1)
    assert m.any(0).all() and m.any(1).all()


def test_temporal_ot_with_context_1_and_full_mask_equals_ot():
    x, y = _random(12, 15, seed=7)
    np.testing.assert_allclose(
        om.temporal_ot_reward(x, y, context=1, mask_width=100), om.ot_reward(x, y), atol=1e-12
    )


def test_temporal_ot_respects_time_and_handles_unequal_lengths():
    x, y = _random(40, 40, seed=8)
    r_ot, r_tot = om.ot_reward(x, y[::-1]), om.temporal_ot_reward(x, y[::-1], context=1)
    np.testing.assert_allclose(r_ot, om.ot_reward(x, y), atol=1e-10)  # OT ignores order
    assert not np.allclose(r_tot, om.temporal_ot_reward(x, y, context=1))  # TemporalOT does not
    for T, Te in [(25, 60), (60, 25)]:
        a, b = _random(T, Te, seed=T)
        r = om.temporal_ot_reward(a, b)
        assert r.shape == (T,) and np.isfinite(r).all() and (r <= 0).all()


# ----- Min-Dist -----
def test_min_dist_hand_computed():
    s = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    e = np.array([[1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(om.min_dist_reward(s, e), [0.0, -(1 - S2), -(1 + S2)], atol=1e-12)
    np.testing.assert_allclose(om.min_dist_reward(s, e, "euclidean"), [0.0, -1.0, -2.0], atol=1e-12)


@pytest.mark.parametrize("metric", om.METRICS)
def test_min_dist_brute_equals_chunked_equals_kdtree(metric, monkeypatch):
    x, y = _random(500, 70, d=4, seed=9)
    brute = -om.cost_matrix(x, y, metric).min(1)
    np.testing.assert_allclose(om.min_dist_reward(x, y, metric), brute, atol=1e-9)
    monkeypatch.setattr(om, "_CHUNK_ENTRIES", 70 * 7)  # 7 rows per block, last block partial
    np.testing.assert_allclose(om.min_dist_reward(x, y, metric), brute, atol=1e-9)
    np.testing.assert_allclose(om.min_dist_reward(x, y, metric, method="kdtree"), brute, atol=1e-9)


def test_min_dist_ignores_expert_order():
    x, y = _random(30, 20, seed=10)
    perm = np.random.default_rng(0).permutation(20)
    np.testing.assert_allclose(om.min_dist_reward(x, y), om.min_dist_reward(x, y[perm]), atol=1e-14)


# ----- Seg-match -----
@pytest.mark.parametrize(
    "T, Te, expected",
    [
        (4, 4, [[0, 1], [1, 2], [2, 3], [3, 4]]),  # T = T_e: one state each
        (3, 6, [[0, 2], [2, 4], [4, 6]]),  # T_e = n T
        (5, 12, [[0, 3], [3, 6], [6, 8], [8, 10], [10, 12]]),  # q = 2, l = 2: first two longer
        (5, 3, [[0, 1], [1, 2], [2, 3], [2, 3], [2, 3]]),  # T > T_e: last expert state
        (4, 1, [[0, 1]] * 4),  # T_e = 1
    ],
)
def test_segment_bounds_hand_computed(T, Te, expected):
    np.testing.assert_array_equal(om.segment_bounds(T, Te), expected)


@pytest.mark.parametrize("T, Te", [(7, 7), (7, 50), (13, 100), (1, 9), (999, 1000)])
def test_segment_bounds_partition_the_expert(T, Te):
    b = om.segment_bounds(T, Te)
    assert b[0, 0] == 0 and b[-1, 1] == Te and (b[1:, 0] == b[:-1, 1]).all()
    assert set(np.diff(b, axis=1).ravel()) <= {Te // T, Te // T + 1}


def test_seg_match_hand_computed_and_against_min_dist():
    s = np.array([[1.0, 0.0], [0.0, 1.0]])
    e = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])
    # Gamma_1 = {e1, e2}, Gamma_2 = {e3, e4}.
    np.testing.assert_allclose(om.seg_match_reward(s, e), [-(1 - S2), -1.0], atol=1e-12)
    np.testing.assert_allclose(om.min_dist_reward(s, e), [0.0, 0.0], atol=1e-12)
    # T = T_e: one-to-one, r_t = -Dist(s_t, s^e_t).
    x, y = _random(9, 9, seed=11)
    np.testing.assert_allclose(
        om.seg_match_reward(x, y), -np.diag(om.cost_matrix(x, y)), atol=1e-12
    )


def test_seg_match_depends_on_expert_order():
    x, y = _random(10, 30, seed=12)
    assert not np.allclose(om.seg_match_reward(x, y), om.seg_match_reward(x, y[::-1]))


@pytest.mark.parametrize("T, Te", [(6, 17), (20, 20), (30, 11)])
@pytest.mark.parametrize("metric", om.METRICS)
def test_seg_match_equals_brute_force_over_segments(T, Te, metric):
    x, y = _random(T, Te, seed=T + Te)
    C = om.cost_matrix(x, y, metric)
    brute = [-C[t, lo:hi].min() for t, (lo, hi) in enumerate(om.segment_bounds(T, Te))]
    np.testing.assert_allclose(om.seg_match_reward(x, y, metric), brute, atol=1e-12)


# ----- general window form (App. C.2) -----
@pytest.mark.parametrize("T, Te", [(10, 30), (30, 10), (12, 12)])
def test_window_reward_special_cases(T, Te):
    x, y = _random(T, Te, seed=13)
    np.testing.assert_allclose(
        om.window_reward(x, y, 0, 0, Te), om.min_dist_reward(x, y), atol=1e-12
    )
    if Te % T == 0:
        n = Te // T
        np.testing.assert_allclose(
            om.window_reward(x, y, n - 1, n, 0), om.seg_match_reward(x, y), atol=1e-12
        )
    if T >= Te:
        np.testing.assert_allclose(
            om.window_reward(x, y, 0, 1, 0), om.seg_match_reward(x, y), atol=1e-12
        )


def test_window_reward_hand_computed():
    s = np.array([[0.0], [1.0], [2.0]])
    e = np.array([[0.0], [5.0], [1.5]])
    # b = 1, a = 1, c = 0: W(1) = {e1}, W(2) = {e1, e2}, W(3) = {e2, e3}.
    np.testing.assert_allclose(om.window_reward(s, e, 1, 1, 0, "euclidean"), [0.0, -1.0, -0.5])


# ----- post-processing -----
def test_squash_and_best_expert():
    np.testing.assert_allclose(om.squash([0.0, -1.0], 5.0, 2.0), [5.0, 5.0 * np.exp(-2.0)])
    s = np.array([[1.0, 0.0], [0.0, 1.0]])
    far, same = np.array([[-1.0, 0.1], [0.1, -1.0]]), s.copy()
    r = om.best_expert_rewards(s, [far, same], om.seg_match_reward, om.squash)
    np.testing.assert_allclose(r, [1.0, 1.0])  # the identical expert: exp(0) everywhere
    with pytest.raises(ValueError, match="at least one expert"):
        om.best_expert_rewards(s, [], om.seg_match_reward, om.squash)


def test_gaussian_smooth():
    r = np.zeros(21)
    r[10] = 1.0
    w = np.exp(-(np.arange(-10, 11) ** 2) / (2 * 0.5**2))
    np.testing.assert_allclose(om.gaussian_smooth(r), w / w.sum(), atol=1e-12)
    np.testing.assert_allclose(om.gaussian_smooth(np.full(8, -0.3)), -0.3, atol=1e-12)
    np.testing.assert_array_equal(om.gaussian_smooth([0.7]), [0.7])


def test_labelers_registry():
    assert set(om.LABELERS) == {"ot", "temporalOT", "minDist", "segMatch"}
    x, y = _random(15, 18, seed=14)
    for name, fn in om.LABELERS.items():
        r = fn(x, y)
        assert r.shape == (15,) and np.isfinite(r).all() and (r <= 1e-12).all(), name


# ----- bad input -----
@pytest.mark.parametrize("name", sorted(om.LABELERS))
def test_bad_inputs_raise_clear_errors(name):
    fn = om.LABELERS[name]
    good = np.ones((4, 3))
    with pytest.raises(ValueError, match=r"\(T, d\)"):
        fn(np.ones(4), good)
    with pytest.raises(ValueError, match="dimension"):
        fn(good, np.ones((4, 2)))
    with pytest.raises(ValueError, match="empty"):
        fn(np.ones((0, 3)), good)
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf values in rows \[2\]"):
        fn(good, bad)
    zero = good.copy()
    zero[1] = 0.0
    with pytest.raises(ValueError, match=r"states rows \[1\] have zero norm"):
        fn(zero, good)
    with pytest.raises(ValueError, match="unknown metric"):
        fn(good, good, metric="manhattan")
    assert np.isfinite(fn(zero, good, metric="euclidean")).all()


def test_sinkhorn_bad_inputs():
    C = np.ones((3, 4))
    with pytest.raises(ValueError, match="epsilon"):
        om.sinkhorn(C, epsilon=0.0)
    with pytest.raises(ValueError, match="marginal a"):
        om.sinkhorn(C, a=np.ones(2))
    with pytest.raises(ValueError, match="mask must be a bool"):
        om.sinkhorn(C, mask=np.ones((3, 4)))
    with pytest.raises(ValueError, match="without any allowed pair"):
        om.sinkhorn(C, mask=np.eye(3, 4, dtype=bool))
    with pytest.raises(ValueError, match="finite"):
        om.sinkhorn(np.full((2, 2), np.inf))
    with pytest.raises(ValueError, match="epsilon"):
        om.ot_reward(np.ones((2, 2)), np.ones((2, 2)), epsilon=-1.0)


# ----- review fixes: empty windows, integer and finite checks, Sinkhorn convergence -----
def _line():  # s_t = t against s^e_j = 10 j (1-D, euclidean): Dist(s_t, s^e_j) = |t - 10 j|
    return np.arange(1.0, 5.0)[:, None], 10.0 * np.arange(1.0, 5.0)[:, None]


@pytest.mark.parametrize(
    ("a", "b", "c", "expected"),
    [
        (0, 0.5, 0, [-9, -8, -7, -16]),  # t = 1: floor(0.5) + 0 = 0 < 1, empty -> s^e_1
        (2, 0.3, 0, [-9, -8, -7, -6]),  # t = 1..3 empty, t = 4: [1, 1]
        (0, 0, 0, [-9, -8, -7, -6]),  # every window empty -> s^e_1
        (0, 0, 4, [-9, -8, -7, -6]),  # Min-Dist
        (0, 2, 0, [-19, -38, -37, -36]),  # past T_e from t = 3 -> s^e_4
    ],
)
def test_window_reward_empty_windows_by_hand(a, b, c, expected):
    s, e = _line()
    np.testing.assert_allclose(om.window_reward(s, e, a, b, c, "euclidean"), expected)


@pytest.mark.parametrize(
    ("a", "b", "c", "match"),
    [
        (1.5, 1, 0, "a must be an integer"),
        (0, 1, 2.0, "c must be an integer"),
        (True, 1, 0, "a must be an integer"),
        (-1, 1, 0, "a must be >= 0"),
        (0, float("nan"), 0, "b must be a finite number"),
        (0, float("inf"), 0, "b must be a finite number"),
        (0, -0.5, 0, "b must be a finite number"),
        (0, "1", 0, "b must be a finite number"),
    ],
)
def test_window_reward_rejects_bad_parameters(a, b, c, match):
    s, e = _line()
    with pytest.raises(ValueError, match=match):
        om.window_reward(s, e, a, b, c, "euclidean")


def test_integer_and_nan_checks():
    with pytest.raises(ValueError, match="T must be an integer"):
        om.segment_bounds(3.0, 5)
    assert om.segment_bounds(np.int64(3), 5).dtype.kind == "i"
    with pytest.raises(ValueError, match="NaN"):
        om.squash([0.0, np.nan])
    with pytest.raises(ValueError, match="NaN"):
        om.gaussian_smooth([1.0, np.inf, 0.0])
    with pytest.raises(ValueError, match="context"):
        om.context_cost(np.ones((3, 3)), 2.5)
    s, e = _line()
    nan_labeler = lambda x, y: np.full(len(x), np.nan)  # noqa: E731
    with pytest.raises(ValueError, match="NaN"):
        om.best_expert_rewards(s, [e, e], nan_labeler, om.squash)


def test_best_expert_rewards_per_trajectory_bounds():
    # Two trajectories of one state each, two experts: each trajectory picks its nearest expert.
    s = np.array([[1.0], [9.0]])
    experts = [np.array([[0.0]]), np.array([[10.0]])]
    label = lambda x, y: om.min_dist_reward(x, y, "euclidean")  # noqa: E731
    r = om.best_expert_rewards(s, experts, label, om.squash, traj_bounds=np.array([0, 1, 2]))
    np.testing.assert_allclose(r, np.exp([-1.0, -1.0]))
    one = om.best_expert_rewards(s, experts, label, om.squash)  # one trajectory: one expert
    np.testing.assert_allclose(one, np.exp([-1.0, -9.0]))  # ties -> the first expert


def test_sinkhorn_error_is_exposed_and_shrinks_with_iterations():
    x, y = _random(40, 50, seed=3)
    C = om.cost_matrix(x, y)
    P = om.sinkhorn(C, 1e-3, 100)
    assert om.column_error(P) == pytest.approx(np.abs(P.sum(0) - 1 / 50).sum())
    np.testing.assert_allclose(P.sum(1), 1 / 40, atol=1e-12)  # rows exact after each iteration
    r, err100, it100 = om.ot_reward(x, y, epsilon=1e-3, return_error=True)
    _, err5000, _ = om.ot_reward(x, y, epsilon=1e-3, n_iters=5000, return_error=True)
    r_tol, err_tol, it_tol = om.ot_reward(x, y, epsilon=1e-3, n_iters=5000, tol=1e-3,
                                          return_error=True)  # fmt: skip
    assert it100 == 100 and it_tol % 10 == 0 and 100 < it_tol < 5000
    assert err5000 < err_tol < 1e-3 < err100
    np.testing.assert_allclose(r, om.ot_reward(x, y, epsilon=1e-3))
    _, e_t, _ = om.temporal_ot_reward(x, y, epsilon=1e-3, return_error=True)
    assert e_t > 0
    with pytest.raises(ValueError, match="n_iters must be an integer"):
        om.sinkhorn(C, n_iters=10.5)


def test_the_fast_sinkhorn_is_the_plain_log_domain_iteration():
    """sinkhorn (kernel scalings, absorption, underflow fallback) = sinkhorn_log (the paper's two
    lines) iterate for iterate: batched, masked, uneven marginals, and at eps 1e-3 where the
    kernel underflows."""
    rng = np.random.default_rng(0)
    C = om.cost_matrix(rng.normal(size=(40, 5)), rng.normal(size=(30, 5)))
    mask = np.abs(np.arange(40)[:, None] * 30 / 40 - np.arange(30)[None, :]) <= 4
    a = rng.uniform(0.5, 1.5, 40)
    cases = [dict(epsilon=0.01), dict(epsilon=1e-3), dict(epsilon=0.01, mask=mask),
             dict(epsilon=0.05, a=a / a.sum(), n_iters=7)]  # fmt: skip
    for kw in cases:
        fast, plain = om.sinkhorn(C, **kw), om.sinkhorn_log(C, **kw)
        np.testing.assert_allclose(fast, plain, rtol=1e-9, atol=1e-15)
    batch = np.stack([C, 2 * C])
    np.testing.assert_allclose(om.sinkhorn(batch), om.sinkhorn_log(batch), rtol=1e-9, atol=1e-15)


def test_folding_the_scalings_by_multiplying_gives_the_plans_of_the_exp_restart(monkeypatch):
    """Speed trick (benchmarks/README.md, "Sinkhorn levers"): an absorption folds u, v into K by
    one multiply instead of recomputing exp; its plans are sinkhorn_log's and the exp restart's
    (_FOLD_BOUND = 0), at 1e-9, and the cases below do fold."""
    walks = 1.0 + np.cumsum(np.random.default_rng(1).normal(0, 0.05, size=(2, 300, 17)), axis=1)
    rng = np.random.default_rng(0)
    C = om.cost_matrix(rng.normal(size=(60, 5)), rng.normal(size=(50, 5)))
    cases = [(C, {}), (C, dict(epsilon=1e-3)), (C, dict(mask=om.band_mask(60, 50, 4))),
             (np.stack([C, 2 * C]), {}), (om.cost_matrix(*walks, "euclidean"), {})]  # fmt: skip
    restarts = []
    real_restart = om._restart
    monkeypatch.setattr(om, "_restart", lambda *a: restarts.append(1) or real_restart(*a))
    folded = []
    for cost, kw in cases:
        restarts.clear()
        fast, iters = om.sinkhorn(cost, **kw, return_iters=True)
        n_fast = len(restarts)
        with monkeypatch.context() as m:
            m.setattr(om, "_FOLD_BOUND", 0.0)
            restarts.clear()
            exp_restart = om.sinkhorn(cost, **kw)
            folded.append(len(restarts) > n_fast)
        np.testing.assert_allclose(fast, exp_restart, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(fast, om.sinkhorn_log(cost, **kw), rtol=1e-9, atol=1e-15)
        assert iters == 100
    assert all(folded)  # each case folded instead of restarting at least once


def test_sinkhorn_stopped_at_a_tolerance_is_the_plain_iteration_run_as_long():
    """tol (opt-in; the paper runs 100 iterations): the plan after the counted iterations is
    sinkhorn_log's after as many."""
    x, y = _random(40, 50, seed=3)
    C = om.cost_matrix(x, y)
    for eps, tol in ((0.05, 1e-6), (0.01, 1e-2)):
        P, iters = om.sinkhorn(C, eps, 5000, tol=tol, return_iters=True)
        assert iters % 10 == 0 and iters < 5000 and om.column_error(P) < tol
        np.testing.assert_allclose(P, om.sinkhorn_log(C, eps, iters), rtol=1e-9, atol=1e-15)
