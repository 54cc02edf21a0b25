"""otirl-min: optimal-transport and optimisation-free reward labelers for inverse RL (NumPy only).

Every labeler maps a non-expert trajectory tau = (s_1..s_T) and an expert tau^e = (s^e_1..s^e_Te),
given as (T, d) and (T_e, d) arrays of states, to raw rewards r (T,), r <= 0 (paper §3-4):

  OT          r_i = -sum_j C_ij mu*_ij,   mu* = entropic OT plan, marginals 1/T and 1/T_e    (§3.1)
  TemporalOT  r_i = -sum_j C~_ij mu*_ij,  C~_ij = 1/k_c sum_h c(s_{i+h}, s^e_{j+h}),
              mu* restricted to the band |j - i| <= k_m                                    (§3.2)
  Min-Dist    r_t = -min_{s^e in tau^e} Dist(s_t, s^e)                                      (§4.1)
  Seg-match   r_t = -min_{s^e in Gamma_t} Dist(s_t, s^e), Gamma_t the t-th of T contiguous
              expert segments                                                               (§4.2)

This file is the paper's method and nothing else: these labelers, the post-processing that turns
raw rewards into the rewards an agent learns from (squashing, the best of several experts,
smoothing), and the two ways the paper uses them: relabeling an offline dataset's true rewards
(§5.1, App. A.1) and rewarding an online episode against demos (App. B.1). It imports nothing of
the project (datasets, envs, scores: offline_data.py; learners: iql.py). Sections: 1 costs, 2
Sinkhorn, 3-4 labelers, 5 post-processing, 6 offline relabeling and its report, 7 online rewards,
8 input checks.

    >>> import numpy as np, otirl_min
    >>> r = otirl_min.seg_match_reward(np.random.rand(500, 17), np.random.rand(1000, 17))
"""

from __future__ import annotations

import numbers
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.special import logsumexp

METRICS = ("cosine", "euclidean")
Labeler = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (states (T, d), expert) -> r (T,)
Squash = Callable[[np.ndarray], np.ndarray]  # raw rewards -> squashed rewards
_CHUNK_ENTRIES = 4_000_000  # rows x expert states per block of Min-Dist: ~32 MB of float64


# ===== 1. Cost functions =====
def cost_matrix(x, y, metric: str = "cosine") -> np.ndarray:
    """(n, m) costs c(x_i, y_j). cosine: 1 - x.y/(|x||y|) in [0, 2]; euclidean: |x - y|_2."""
    x, y = _checked_unit(x, y, metric)
    if metric == "cosine":
        # DEVIATION: OTR's code uses OTT's Cosine cost, 1 - x.y/(|x||y| + 1e-8), clipped to [0, 2];
        # we drop the 1e-8 ridge, so zero-norm states raise instead of getting cost ~1.
        return np.clip(1.0 - x @ y.T, 0.0, 2.0)
    sq = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    return np.sqrt(np.maximum(sq, 0.0))


# ===== 2. Entropic optimal transport: Sinkhorn in the log domain =====
_TINY = 1e-250  # a kernel sum below this has underflowed (float64 subnormals start at 2e-308)
_LOG_BOUND = 30.0  # scalings outside [e^-30, e^30] are folded back into the potentials
# Scalings within [e^-100, e^100] are folded into K by multiplying (u_i K_ij v_j = the recomputed
# exp up to rounding): an entry K lost below 1e-308 stays below e^-509, no mass. Beyond, K is
# recomputed by exp from the potentials (one exp per entry, the costliest step on AVX2 CPUs).
_FOLD_BOUND = 100.0
# Column-marginal L1 error (column_error) above which `relabel` warns that Sinkhorn has not
# converged. On hopper-medium-replay-local vs its 952-step expert, the paper's eps = 0.01 and 100
# iterations (OTR's) leave a median 0.02, at most 0.15 (OT) / 0.17 (TemporalOT), rewards 1.5%
# (median) off the converged ones; eps = 1e-3 leaves a median 0.40, rewards 24% off.
SINKHORN_WARN_ERROR = 0.2


def sinkhorn_log(cost, epsilon=0.01, n_iters=100, a=None, b=None, mask=None) -> np.ndarray:
    """Entropic OT plan P = argmin <P, C> - eps H(P) s.t. P1 = a, P^T 1 = b, by the plain
    log-domain iteration (an exp per entry per half step); `sinkhorn` is tested equal to it:
        g_j = eps (log b_j - lse_i (f_i - C_ij)/eps),  f_i = eps (log a_i - lse_j (g_j - C_ij)/eps).
    """
    logits = _sinkhorn_logits(cost, epsilon, mask)  # -C/eps, shifted, forbidden pairs at -inf
    n, m = logits.shape[-2:]
    log_a, log_b = np.log(_marginal(a, n, "a")), np.log(_marginal(b, m, "b"))
    f, g = np.zeros(logits.shape[:-2] + (n,)), np.zeros(logits.shape[:-2] + (m,))
    for _ in range(_as_int(n_iters, "n_iters", 1)):
        g = epsilon * (log_b - logsumexp(logits + f[..., :, None] / epsilon, axis=-2))
        f = epsilon * (log_a - logsumexp(logits + g[..., None, :] / epsilon, axis=-1))
    return np.exp(logits + (f[..., :, None] + g[..., None, :]) / epsilon)


def sinkhorn(cost, epsilon=0.01, n_iters=100, a=None, b=None, mask=None, tol=None,
             return_iters=False) -> np.ndarray:  # fmt: skip
    """The plan of `sinkhorn_log`, the same iterates run as kernel scalings: 5-53x faster at 100
    iterations (300-1000 x 1000 costs, eps 0.01 and 1e-3; measured in benchmarks/README.md).

    `cost`: (n, m), or (B, n, m) for B problems at once; `mask` (bool, same shape): False pairs get
    no mass; a, b: the marginals (uniform by default). Each iteration updates the expert side g,
    then the agent side f, so P's rows sum exactly to a. `tol`: stop once the column-marginal L1
    error is below it (checked every 10); return_iters: return (P, the iterations run).

    Log-stabilised Sinkhorn (Schmitzer 2019): P = diag(u) K diag(v), K_ij = exp((f_i + g_j -
    C_ij)/eps), so a half step is one matrix-vector product, v = b / K^T u, u = a / K v. A scaling
    outside [e^-30, e^30] is absorbed into f, g (u = v = 1, K rescaled); a half step whose kernel
    sums underflow is taken as the log-domain line. This is stable at eps = 1e-3 with costs up to
    2, where exp(-2000) underflows.
    """
    logits = _sinkhorn_logits(cost, epsilon, mask)
    n_iters = _as_int(n_iters, "n_iters", 1)
    n, m = logits.shape[-2:]
    marg = [_marginal(a, n, "a"), _marginal(b, m, "b")]  # index 0: agent side f, 1: expert side g
    pots = [np.zeros(logits.shape[:-2] + (n,)), np.zeros(logits.shape[:-2] + (m,))]
    scales, K = _restart(logits, pots, epsilon)
    for it in range(n_iters):
        for side in (1, 0):  # the expert side g first, then the agent f, as POT and TemporalOT
            u, v = scales
            sums = (u[..., None, :] @ K)[..., 0, :] if side == 1 else (K @ v[..., None])[..., 0]
            if (sums > _TINY).all():
                scales[side] = marg[side] / sums
                continue
            pots = _absorb(pots, scales, epsilon)  # underflow: the exact log-domain half step
            other = pots[0][..., :, None] if side == 1 else pots[1][..., None, :]
            lse = logsumexp(logits + other / epsilon, axis=-2 if side == 1 else -1)
            pots[side] = epsilon * (np.log(marg[side]) - lse)
            scales, K = _restart(logits, pots, epsilon)
        largest = max(np.abs(np.log(s)).max() for s in scales)
        if largest > _LOG_BOUND:
            pots = _absorb(pots, scales, epsilon)
            if largest < _FOLD_BOUND:  # one multiply, no exp: benchmarks/README.md, "levers"
                K = scales[0][..., :, None] * K * scales[1][..., None, :]
                scales = [np.ones_like(s) for s in scales]
            else:
                scales, K = _restart(logits, pots, epsilon)
        if tol is not None and (it + 1) % 10 == 0:
            P = scales[0][..., :, None] * K * scales[1][..., None, :]
            if column_error(P, marg[1]) < tol:
                break
    P = scales[0][..., :, None] * K * scales[1][..., None, :]  # P = diag(u) K diag(v)
    return (P, it + 1) if return_iters else P


def _sinkhorn_logits(cost, epsilon, mask) -> np.ndarray:
    """-C/eps with forbidden pairs at -inf, shifted so its largest entry is 0 (same plan)."""
    C, mask = _checked_cost(cost, epsilon, mask)
    logits = -C / epsilon if mask is None else np.where(mask, -C / epsilon, -np.inf)
    return logits - logits.max(axis=(-2, -1), keepdims=True)


def _restart(logits, pots: list, eps: float) -> tuple[list, np.ndarray]:
    """Scalings u = v = 1 and the kernel K_ij = exp((f_i + g_j - C_ij) / eps) of potentials f, g."""
    f, g = pots
    K = np.exp(logits + (f[..., :, None] + g[..., None, :]) / eps)
    return [np.ones_like(f), np.ones_like(g)], K


def _absorb(pots: list, scales: list, eps: float) -> list:
    """Fold the scalings into the potentials: f + eps log u, g + eps log v (same plan)."""
    return [p + eps * np.log(s) for p, s in zip(pots, scales, strict=True)]


def column_error(P: np.ndarray, b=None) -> float:
    """L1 error of the plan's expert-side marginal, sum_j |sum_i P_ij - b_j| (max over a batch);
    the rows are exact after each iteration, so this says how far Sinkhorn is from converging."""
    b = np.full(P.shape[-1], 1.0 / P.shape[-1]) if b is None else b
    return float(np.abs(P.sum(-2) - b).sum(-1).max())


# ===== 3. OT-based labelers: OTR and TemporalOT =====
def _transport_reward(C, mask, epsilon, n_iters, tol, return_error):
    P, iters = sinkhorn(C, epsilon, n_iters, mask=mask, tol=tol, return_iters=True)
    r = -(P * C).sum(axis=1)
    return (r, column_error(P), iters) if return_error else r


def ot_reward(
    states, expert, metric="cosine", epsilon=0.01, n_iters=100, tol=None, return_error=False
):
    """OTR (paper §3.1): r_i = -sum_j C_ij mu*_ij with uniform marginals 1/T and 1/T_e. tol: stop
    Sinkhorn at this column-marginal error; return_error: return (r, the plan's `column_error`,
    the Sinkhorn iterations run)."""
    C = cost_matrix(states, expert, metric)
    # PAPER: §3.1's equation, solved as OTR's code does (OTT: eps = 0.01 absolute, 100 iterations,
    # log domain).
    return _transport_reward(C, None, epsilon, n_iters, tol, return_error)


def context_cost(C: np.ndarray, context: int) -> np.ndarray:
    """C~_ij = (1/k_c) sum_{h<k_c} C_{min(i+h, T-1), min(j+h, T_e-1)} (TemporalOT's clamping)."""
    context = _as_int(context, "context (k_c)", 1)
    T, Te = C.shape
    rows, cols = np.arange(T), np.arange(Te)
    shifted = (
        C[np.minimum(rows + h, T - 1)][:, np.minimum(cols + h, Te - 1)] for h in range(context)
    )
    return sum(shifted) / context


def band_mask(T: int, Te: int, mask_width: int) -> np.ndarray:
    """(T, T_e) bool band of half-width k_m around the diagonal of the T x T_e rectangle."""
    mask_width = _as_int(mask_width, "mask_width (k_m)", 0)
    i, j = np.arange(T)[:, None], np.arange(Te)[None, :]
    # PAPER: §3.2, M_ij = 1 iff |i - j| <= k_m, for T = T_e (TemporalOT's square mask).
    # DEVIATION: the paper applies TemporalOT offline (T != T_e) without saying how. We follow the
    # rectangle's diagonal, |j - i T_e/T| <= k_m, plus the pairs whose time intervals [i/T, (i+1)/T)
    # and [j/T_e, (j+1)/T_e) overlap (north-west-corner coupling): a coupling always exists, even
    # for T_e/T > 2 k_m + 1. For T = T_e this is exactly TemporalOT's band.
    band = np.abs(j * T - i * Te) <= mask_width * T
    overlap = (i * Te < (j + 1) * T) & (j * T < (i + 1) * Te)
    return band | overlap


def temporal_ot_reward(states, expert, metric="cosine", context=3, mask_width=10, epsilon=0.01,
                       n_iters=100, tol=None, return_error=False):  # fmt: skip
    """TemporalOT (paper §3.2): context cost, band-masked Sinkhorn, r_i = -sum_j C~_ij mu*_ij.
    tol and return_error as in `ot_reward`."""
    C = context_cost(cost_matrix(states, expert, metric), context)
    mask = band_mask(*C.shape, mask_width)
    # PAPER: k_c = 3, k_m = 10 (Table 13, TemporalOT's defaults), eps = 0.01, 100 iterations.
    return _transport_reward(C, mask, epsilon, n_iters, tol, return_error)


def ot_plan(states, expert, metric="cosine", epsilon=0.01, n_iters=100):
    """(mu*, C), both (T, T_e): the plan and cost of `ot_reward`, r_i = -sum_j C_ij mu*_ij."""
    C = cost_matrix(states, expert, metric)
    return sinkhorn(C, epsilon, n_iters), C


def temporal_ot_plan(
    states, expert, metric="cosine", context=3, mask_width=10, epsilon=0.01, n_iters=100
):
    """(mu*, C~): the band-masked plan and context cost of `temporal_ot_reward`."""
    C = context_cost(cost_matrix(states, expert, metric), context)
    return sinkhorn(C, epsilon, n_iters, mask=band_mask(*C.shape, mask_width)), C


# ===== 4. Optimisation-free labelers: Min-Dist, Seg-match, windows =====
def min_dist_reward(states, expert, metric="cosine", method="brute") -> np.ndarray:
    """Min-Dist (paper §4.1): r_t = -min_{s^e in tau^e} Dist(s_t, s^e). method "brute": blocks of
    rows against all expert states (never a full T x T_e matrix); "kdtree": scipy's cKDTree (App.
    C.1, O(T log T_e)), fast for small d. Cosine searches unit vectors: |x - y|^2 = 2 cos-dist."""
    states, expert = _checked_unit(states, expert, metric)
    if method == "kdtree":
        d, _ = cKDTree(expert).query(states, k=1)
        return -(0.5 * d * d if metric == "cosine" else d)
    if method != "brute":
        raise ValueError(f"unknown method {method!r}; choose 'brute' or 'kdtree'")
    rows, out = max(1, _CHUNK_ENTRIES // len(expert)), np.empty(len(states))
    sq_e = (expert * expert).sum(1)
    for lo in range(0, len(states), rows):
        x = states[lo : lo + rows]
        if metric == "cosine":
            out[lo : lo + rows] = np.clip(1.0 - (x @ expert.T).max(1), 0.0, 2.0)
        else:
            best = (sq_e[None, :] - 2.0 * (x @ expert.T)).min(1) + (x * x).sum(1)
            out[lo : lo + rows] = np.sqrt(np.maximum(best, 0.0))
    return -out


def segment_bounds(T: int, Te: int) -> np.ndarray:
    """(T, 2) 0-based half-open expert ranges [start, end) of Gamma_1..Gamma_T (paper §4.2).

    PAPER: q = floor(T_e/T), l = T_e mod T, a_t = (t-1)q + 1 + min(t-1, l), b_t = tq + min(t, l)
    (1-based, inclusive): the first l segments are one longer; for t > T_e, the last expert state.
    """
    T, Te = _as_int(T, "T", 1), _as_int(Te, "T_e", 1)
    q, rem = divmod(Te, T)  # rem is the paper's l
    k = np.arange(T)  # k = t - 1
    start = k * q + np.minimum(k, rem)
    end = (k + 1) * q + np.minimum(k + 1, rem)
    past = k >= Te  # only when T > T_e: q = 0, l = T_e, so these segments would be empty
    start[past], end[past] = Te - 1, Te
    return np.stack([start, end], axis=1)


def _window_min_dist(states, expert, bounds: np.ndarray, metric: str) -> np.ndarray:
    """min_{j in [start_t, end_t)} Dist(s_t, s^e_j) for every t, in O(sum of window sizes * d)
    (states, expert already unit rows for cosine)."""
    lengths = bounds[:, 1] - bounds[:, 0]
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    x = states[np.repeat(np.arange(len(states)), lengths)]
    y = expert[np.repeat(bounds[:, 0], lengths) + offsets]
    if metric == "cosine":
        d = np.clip(1.0 - np.einsum("kd,kd->k", x, y), 0.0, 2.0)
    else:
        d = np.linalg.norm(x - y, axis=1)
    return np.minimum.reduceat(d, np.cumsum(lengths) - lengths)


def seg_match_reward(states, expert, metric="cosine") -> np.ndarray:
    """Seg-match (paper §4.2): r_t = -min_{s^e in Gamma_t} Dist(s_t, s^e), O(T d) overall."""
    states, expert = _checked_unit(states, expert, metric)
    return -_window_min_dist(states, expert, segment_bounds(len(states), len(expert)), metric)


def matched_expert_index(states, expert, metric="cosine", bounds=None) -> np.ndarray:
    """(T,) index j of the expert state whose distance Min-Dist (bounds None: all of tau^e) or
    Seg-match (bounds = segment_bounds(T, T_e): j in [start_t, end_t)) takes as r_t = -Dist."""
    C = cost_matrix(states, expert, metric)  # T x T_e in memory: for one trajectory, not a dataset
    if bounds is not None:
        bounds, j = np.asarray(bounds), np.arange(C.shape[1])
        if bounds.shape != (len(C), 2):
            raise ValueError(f"bounds must be ({len(C)}, 2) [start, end) pairs, got {bounds.shape}")
        C = np.where((j >= bounds[:, :1]) & (j < bounds[:, 1:]), C, np.inf)
    return C.argmin(axis=1)


def window_reward(states, expert, a: int, b: float, c: int, metric="cosine") -> np.ndarray:
    """General window form (App. C.2): r_t = -min_{s^e in W(t)} Dist(s_t, s^e), W(t) = {s^e_j :
    j in [floor(b t) - a, floor(b t) + c] cap [1, T_e]} (t, j 1-based; integers a, c >= 0, finite
    b >= 0). Seg-match is (n - 1, n, 0) when T_e = n T, (0, 1, 0) when T >= T_e (other T_e mod T
    need t-dependent bounds); Min-Dist is (0, 0, T_e).
    PAPER: beyond the horizon W(t) = {s^e_{T_e}}.
    DEVIATION: we apply that rule when the window lies past T_e (floor(b t) - a > T_e), not when
    t > T_e: the two agree for Seg-match-like strides, and ours keeps Min-Dist (b = 0) a special
    case for any T. A window that ends before the expert starts (floor(b t) + c < 1, e.g. t = 1
    with b < 1 and c = 0) is, mirroring that rule, {s^e_1}; the paper does not define it.
    """
    a, c = _as_int(a, "a", 0), _as_int(c, "c", 0)
    if isinstance(b, bool) or not isinstance(b, numbers.Real) or not (np.isfinite(b) and b >= 0):
        raise ValueError(f"b must be a finite number >= 0, got {b!r}")
    states, expert = _checked_unit(states, expert, metric)
    Te = len(expert)
    center = np.floor(b * np.arange(1, len(states) + 1)).astype(np.int64)
    lo, hi = np.maximum(center - a, 1), np.minimum(center + c, Te)
    before, past = hi < 1, lo > Te  # empty windows: the first / the last expert state
    lo[before], hi[before] = 1, 1
    lo[past], hi[past] = Te, Te
    return -_window_min_dist(states, expert, np.stack([lo - 1, hi], axis=1), metric)


LABELERS: dict[str, Callable[..., np.ndarray]] = {
    "ot": ot_reward,
    "temporalOT": temporal_ot_reward,
    "segMatch": seg_match_reward,
    "minDist": min_dist_reward,
}


# ===== 5. Post-processing: squashing, multiple experts, smoothing =====
def squash(r, alpha: float = 1.0, beta: float = 1.0) -> np.ndarray:
    """alpha * exp(beta * r) (App. A.1): maps raw rewards r <= 0 into (0, alpha]."""
    return alpha * np.exp(beta * _finite_1d(r, "rewards to squash"))


def best_expert_rewards(
    states, experts: Sequence[np.ndarray], labeler: Labeler, squash_fn: Squash, traj_bounds=None
) -> np.ndarray:
    """Label against every expert and keep the squashed rewards with the highest return.

    PAPER: §5.3 / OTR's aggregate_top_k with k = 1: one expert's rewards, never averaged; the first
    wins a tie. `traj_bounds` (trajectory starts, then len(states)): each of several trajectories
    gets its own best expert, in one pass: only right for a per-state labeler (Min-Dist).
    """
    if len(experts) == 0:
        raise ValueError("best_expert_rewards needs at least one expert trajectory")
    cand = np.stack([squash_fn(labeler(states, expert)) for expert in experts])  # (K, N)
    return _best_of(cand, traj_bounds)


def _best_of(cand: np.ndarray, traj_bounds=None) -> np.ndarray:
    """Per trajectory, the row of cand (K experts' squashed rewards, (K, N)) of highest return."""
    if not np.isfinite(cand).all():
        raise ValueError("the labeler or squash_fn gave NaN/inf rewards")
    bounds = np.array([0, cand.shape[1]]) if traj_bounds is None else np.asarray(traj_bounds)
    best = np.argmax(np.add.reduceat(cand, bounds[:-1], axis=1), axis=0)  # (trajectories,)
    return cand[np.repeat(best, np.diff(bounds)), np.arange(cand.shape[1])]


def gaussian_smooth(r, std: float = 0.5, radius: int | None = None) -> np.ndarray:
    """Gaussian-kernel smoothing of an episode's rewards (App. B.1: std 0.5, radius T/2); the
    edges are reflected (scipy's default) so that the first and last steps are not pulled to 0."""
    r = _finite_1d(r, "rewards to smooth")
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f"rewards must be a non-empty 1-D array, got shape {r.shape}")
    if not std > 0:
        raise ValueError(f"std must be > 0, got {std}")
    radius = len(r) // 2 if radius is None else int(radius)
    return gaussian_filter1d(r, sigma=std, radius=radius) if radius > 0 else r.copy()


# ===== 6. Offline relabeling (§5.1, App. A.1): `relabel`, then its report =====
# PAPER: §5.1 / App. A.1 (as OTR's train_offline.py), drop the true rewards, take the dataset's
# top-K trajectories as experts, label each with its best expert's squashed rewards, scale, add a
# bias.
REWARDS = ("oracle", *LABELERS)  # the paper's columns: oracle, OT, TemporalOT, Seg-match, Min-Dist
DOMAINS = ("mujoco", "adroit", "antmaze")


def relabel(dataset: dict, reward: str, domain: str = "mujoco", n_experts: int = 1,
            metric: str = "cosine", name: str = "dataset", verbose: bool = True,
            start_xy=None, sinkhorn_tol=None,
            workers: int = 1) -> tuple[np.ndarray, dict]:  # fmt: skip
    """Per-transition rewards (N,) float32 for `dataset` after squash, scale and bias, and the
    stats of `label_report` (printed when verbose).

    dataset: "observations" (N, S), "rewards" (N,), "traj_bounds" (trajectory starts, then N), as
    from offline_data.load_dataset. reward: "oracle" (true rewards, OTR's use_dataset_reward
    scaling) or a LABELERS name. domain: "mujoco", "adroit" or "antmaze" (sets squashing, expert
    rule, bias). name: for the report; start_xy: AntMaze's evaluation start in the dataset's frame
    (None: (0, 0), D4RL's). sinkhorn_tol (OT, TemporalOT): stop each Sinkhorn once its column
    error is below it (None: the paper's 100 iterations; the iterations run are in the stats).
    workers: processes that label contiguous shares of the trajectories (the same rewards for
    any number). A missing key, rewards of another length than the observations or bad bounds
    are a ValueError naming them.
    """
    obs, true_r, bounds = _checked_dataset(dataset, reward, domain)
    workers = _as_int(workers, "workers", 1)
    antmaze, t0 = domain == "antmaze", time.perf_counter()
    experts, r, errors, iters = np.zeros(0, dtype=np.int64), true_r, [], []
    if reward != "oracle":
        experts = select_experts(dataset, domain, n_experts, start_xy)
        expert_states = [obs[bounds[k] : bounds[k + 1]] for k in experts]
        args = (expert_states, reward, metric, antmaze, sinkhorn_tol)
        if workers == 1:
            r, errors, iters = _label_all(obs, bounds, *args, verbose)
        else:
            r, errors, iters = _label_in_processes(obs, bounds, args, workers)
    seconds = time.perf_counter() - t0
    scale, bias = _scale_bias(_traj_returns(r, bounds), reward, antmaze)
    final = r * scale + bias
    stats = label_report(r, final, true_r, bounds, experts, scale=scale, bias=bias, errors=errors,
                         seconds=seconds, reward=reward, metric=metric, antmaze=antmaze,
                         name=name, verbose=verbose, iterations=iters)  # fmt: skip
    if stats["sinkhorn_error"] > SINKHORN_WARN_ERROR:
        warnings.warn(_unconverged_message(stats["sinkhorn_error"]), RuntimeWarning, stacklevel=2)
    return final.astype(np.float32), stats


def select_experts(dataset: dict, domain: str, n_experts: int = 1, start_xy=None) -> np.ndarray:
    """Indices of the top-K trajectories by true return, best first.

    DEVIATION: AntMaze ranks by return / (1e-4 + |xy of the first observation|) in OTR's code,
    i.e. success near D4RL's start cell, the origin (np.argpartition: the same set, unordered). We
    use |first xy - start_xy|, start_xy the evaluation start in the dataset's frame (None: (0, 0),
    OTR's rule), to pick the same experts in D4RL's and gymnasium-robotics' (Minari's) frame.
    """
    bounds = dataset["traj_bounds"]
    score = _traj_returns(dataset["rewards"], bounds)
    if domain == "antmaze":
        xy = np.zeros(2) if start_xy is None else np.asarray(start_xy, dtype=np.float64)
        if xy.shape != (2,) or not np.isfinite(xy).all():
            raise ValueError(f"start_xy must be two finite numbers (x, y), got {start_xy!r}")
        first_xy = np.asarray(dataset["observations"])[bounds[:-1], :2]
        score = score / (1e-4 + np.linalg.norm(first_xy - xy, axis=1))
    n_experts = _as_int(n_experts, "n_experts", 1)
    if n_experts > len(score):
        raise ValueError(f"n_experts must be in [1, {len(score)}] (trajectories), got {n_experts}")
    return np.argsort(-score, kind="stable")[:n_experts]


def _label_all(obs, bounds, experts, reward, metric, antmaze, tol, verbose=False) -> tuple:
    """Squashed rewards (N,) of every trajectory against its best-matching expert, and the
    column-marginal errors and iterations of the Sinkhorn plans solved (none for Min-Dist and
    Seg-match)."""
    S = obs.shape[1]
    if reward == "minDist":
        squash_fn = _squash_fn(reward, 1, S, antmaze)
        return _min_dist_all(obs, bounds, experts, metric, squash_fn), [], []
    r, errors, iters = np.empty(len(obs)), [], []
    n, t0 = len(bounds) - 1, time.perf_counter()
    for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        squash_fn = _squash_fn(reward, hi - lo, S, antmaze)
        r[lo:hi], plans = _label_trajectory(obs[lo:hi], experts, reward, metric, squash_fn, tol)
        errors += [err for err, _ in plans]
        iters += [it for _, it in plans]
        elapsed = time.perf_counter() - t0
        if verbose and elapsed > 5.0 and (k + 1) % max(1, n // 10) == 0:  # progress of long runs
            print(f"[relabel]   {k + 1}/{n} trajectories, {elapsed:.1f} s", flush=True)
    return r, errors, iters


def _label_in_processes(obs, bounds, args: tuple, workers: int) -> tuple:
    """_label_all in `workers` processes, each on a contiguous share of the trajectories of about
    N / workers transitions, the shares put back in order: the rewards of one process (speed:
    benchmarks/README.md, "Labeling levers")."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    cuts = np.searchsorted(bounds, np.linspace(0, bounds[-1], workers + 1)[1:-1])
    edges = np.unique(np.concatenate([[0], cuts, [len(bounds) - 1]]))  # trajectory indices
    spawn = multiprocessing.get_context("spawn")  # not fork: the caller may hold torch's threads
    with ProcessPoolExecutor(max_workers=len(edges) - 1, mp_context=spawn) as pool:
        jobs = [pool.submit(_label_all, obs[bounds[a] : bounds[b]], bounds[a : b + 1] - bounds[a],
                            *args) for a, b in zip(edges[:-1], edges[1:], strict=True)]  # fmt: skip
        parts = [job.result() for job in jobs]  # (r, errors, iterations) of each share
    r = np.concatenate([p[0] for p in parts])
    return r, [e for p in parts for e in p[1]], [i for p in parts for i in p[2]]


def _label_trajectory(states, experts, reward, metric, squash_fn, tol=None) -> tuple:
    """One trajectory's squashed rewards against its best expert, and the (column-marginal error,
    iterations) of its Sinkhorn plans (one per expert for OT and TemporalOT, none for Seg-match)."""
    if reward == "segMatch":
        labeler = lambda s, e: seg_match_reward(s, e, metric)  # noqa: E731
        return best_expert_rewards(states, experts, labeler, squash_fn), []
    labels = [LABELERS[reward](states, e, metric, tol=tol, return_error=True) for e in experts]
    return _best_of(np.stack([squash_fn(raw) for raw, *_ in labels])), [p for _, *p in labels]


def _min_dist_all(obs, bounds, experts, metric, squash_fn) -> np.ndarray:
    """Min-Dist labels each state on its own, so all N states go against each expert in one
    blocked pass, each trajectory then keeping its best expert (same rewards as per trajectory).
    Measured (one thread, Intel Xeon, other core busy; T_e = 1000, d = 17): 2.1x faster than per
    trajectory for 4000 x 50-step trajectories, 1.1x at 200 steps, no gain at 1000 steps."""
    labeler = lambda s, e: min_dist_reward(s, e, metric)  # noqa: E731
    return best_expert_rewards(obs, experts, labeler, squash_fn, traj_bounds=bounds)


def _squash_fn(reward: str, T: int, S: int, antmaze: bool) -> Squash:
    """The squashing of App. A.1 / Table 3 for one trajectory of length T (S: obs size).

    PAPER: Table 3, OT and TemporalOT use 5 exp(5 T r / S) with T = 1000, OTR's episode_length;
    Seg-match and Min-Dist exp(r).
    DEVIATION: T is the trajectory's own length n. This reproduces OTR: it pads both trajectories
    to 1000 atoms of mass 1/1000, so its plan rows sum to 1/1000, its plan is (n/1000) times ours
    (masses 1/n) and 1000 r_OTR = n r_ours = minus the plan-weighted mean cost (checked against an
    OTT-style loop to 1e-9, the 1e-8 ridge of OTT's cosine alone). The literal 1000 with 1/n
    masses would sharpen the exponent by 1000/n (5-10x for Adroit's 100-200-step episodes).
    DEVIATION: AntMaze uses beta = 1 without /S (OTR's AntMaze config, normalize_by_atom=False);
    Table 3 and App. A.1 say 5 exp(5 T r / S) "throughout all experiments".
    """
    if reward in ("ot", "temporalOT"):
        beta = 1.0 if antmaze else 5.0 / S
        return lambda raw: squash(T * raw, alpha=5.0, beta=beta)
    return lambda raw: squash(raw, alpha=1.0, beta=1.0)


def _scale_bias(returns: np.ndarray, reward: str, antmaze: bool) -> tuple[float, float]:
    """PAPER: App. A.1, scale 1000 / (max_return - min_return) over the (relabeled) trajectories,
    bias -2 for AntMaze, 0 otherwise; scale 1 if all returns are equal. The oracle as OTR's code
    (use_dataset_reward): AntMaze scale 1, bias -1."""
    spread = returns.max() - returns.min()
    scale = 1.0 if (reward == "oracle" and antmaze) or spread <= 0 else 1000.0 / spread
    bias = (-1.0 if reward == "oracle" else -2.0) if antmaze else 0.0
    return scale, bias


def _traj_returns(r: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    return np.add.reduceat(np.asarray(r, dtype=np.float64), bounds[:-1])


def label_report(r, final, true_r, bounds, experts, *, scale, bias, errors, seconds, reward,
                 metric="cosine", antmaze=False, name="dataset", verbose=True,
                 iterations=()) -> dict:  # fmt: skip
    """The stats of a relabeling, printed when verbose: the experts, how well the relabeled
    returns rank the true ones, the rewards' spread beside the true ones', the largest Sinkhorn
    column-marginal error (0 for the optimisation-free labelers).

    r: the squashed rewards (the true ones for the oracle), final: r * scale + bias, experts: the
    experts' trajectory indices, errors, iterations: the column errors and iterations of every
    Sinkhorn plan solved. Returns grow with length (alive bonuses): the per-step means' rank
    correlation shows ranking beyond length; a small per-step spread weakly correlated to the true
    reward is an alive bonus (docs/iql.md: the Min-Dist/OT collapse on hopper-medium-replay-local).
    """
    lengths, oracle_antmaze = np.diff(bounds), reward == "oracle" and antmaze  # its scale is 1
    returns, true_returns = _traj_returns(r, bounds), _traj_returns(true_r, bounds)
    stats = dict(
        expert_indices=experts.tolist(),
        expert_lengths=lengths[experts].tolist(),
        expert_returns=true_returns[experts].tolist(),
        labeling_seconds=seconds,
        spearman=_correlation(returns, true_returns, rank=True),
        spearman_per_step=_correlation(returns / lengths, true_returns / lengths, rank=True),
        pearson_per_step=_correlation(final, true_r, rank=False),
        reward_mean=float(final.mean()),
        reward_std=float(final.std()),
        true_reward_mean=float(true_r.mean()),
        true_reward_std=float(true_r.std()),
        sinkhorn_error=max([0.0, *errors]),
        sinkhorn_iterations=[int(q) for q in np.percentile(iterations, [0, 50, 100])]
        if len(iterations)
        else [0, 0, 0],  # min, median, max
        scale=scale,
        bias=bias,
        constant_returns=bool(returns.max() == returns.min() and not oracle_antmaze),
        relabeled_returns=returns,
        true_returns=true_returns,
    )
    if verbose:
        lines = _report_lines(stats, reward, metric, name, lengths)
        print("\n".join(f"[relabel] {line}" for line in lines))
    return stats


def _correlation(x: np.ndarray, y: np.ndarray, rank: bool) -> float:
    """Spearman's rho (rank) or Pearson's r; NaN for fewer than 2 points or a constant side."""
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    if not rank:
        return float(np.corrcoef(x, y)[0, 1])
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic)


def _report_lines(s: dict, reward: str, metric: str, name: str, lengths) -> list[str]:
    lines = [
        f"{reward} ({metric}, K={max(1, len(s['expert_indices']))}) on {name}: {len(lengths)} "
        f"trajectories, {lengths.sum()} transitions labeled in {s['labeling_seconds']:.2f} s"
    ]
    for j, k in enumerate(s["expert_indices"]):
        lines.append(
            f"  expert {j + 1}: trajectory #{k}, length {lengths[k]}, "
            f"true return {s['true_returns'][k]:.1f}"
        )
    if s["constant_returns"]:
        lines.append("  WARNING: all trajectories have the same return; scale set to 1")
    lines += [
        f"  scale {s['scale']:.4g}, bias {s['bias']:g}; Spearman rho(relabeled, true trajectory "
        f"returns) = {s['spearman']:.3f} (per-step means: {s['spearman_per_step']:.3f})",
        f"  per-step reward {s['reward_mean']:.3f} +- {s['reward_std']:.3f} (true reward "
        f"{s['true_reward_mean']:.3f} +- {s['true_reward_std']:.3f}); Pearson r(per-step "
        f"relabeled, true) = {s['pearson_per_step']:.3f}",
    ]
    if reward in ("ot", "temporalOT"):
        lo, med, hi = s["sinkhorn_iterations"]
        lines.append(f"  largest Sinkhorn column-marginal error {s['sinkhorn_error']:.3g}; "
                     f"iterations min {lo}, median {med}, max {hi}")  # fmt: skip
    return lines


def _unconverged_message(error: float) -> str:
    msg = f"Sinkhorn did not converge: a plan's column marginals are off by {error:.3g} (L1) "
    msg += f"> {SINKHORN_WARN_ERROR}; the OT rewards differ from the converged ones. Raise "
    return msg + "n_iters or epsilon (the paper: eps = 0.01, 100 iterations)."


# ===== 7. Online rewards (App. B.1): one episode at a time, against each demo =====
# PAPER: App. B.1 (as TemporalOT's code), no squashing online; the raw rewards r <= 0 are scaled
# by a fixed factor set after the first episode, 10 / sum_t |r_t|, and Seg-match is
# Gaussian-smoothed.
ONLINE_REWARDS = ("ot", "temporalOT", "segMatch", "segWindow", "minDist")
ONLINE_SCALE_TARGET = 10.0  # PAPER: App. B.1 (TemporalOT's auto_rew_scale_factor)
SEG_WINDOW = (5, 4)  # segWindow: W(t) = [floor(b t) - 5, floor(b t) + 4], 10 expert states


def online_labeler(reward: str, metric: str = "cosine") -> Labeler:
    """The raw labeler of an online reward: (episode states (T, d), demo (T_e, d)) -> r (T,).
    TemporalOT: k_c = 3, k_m = 10 (Table 13); Seg-match: gaussian_smooth(std 0.5); segWindow (Table
    13's Seg-window, size 10): window_reward (5, T_e/T, 4), around floor(t T_e / T)."""
    if reward not in ONLINE_REWARDS:
        raise ValueError(f"unknown online reward {reward!r}; choose one of {ONLINE_REWARDS}")
    a, c = SEG_WINDOW
    return {
        "ot": lambda s, e: ot_reward(s, e, metric),
        "temporalOT": lambda s, e: temporal_ot_reward(s, e, metric, context=3, mask_width=10),
        "segMatch": lambda s, e: gaussian_smooth(seg_match_reward(s, e, metric), std=0.5),
        "segWindow": lambda s, e: window_reward(s, e, a, len(e) / len(s), c, metric),
        "minDist": lambda s, e: min_dist_reward(s, e, metric),
    }[reward]


def first_episode_scale(raw: np.ndarray, target: float = ONLINE_SCALE_TARGET) -> float:
    """PAPER: App. B.1, the fixed scale target / sum_t |r_t| of the first episode's raw rewards."""
    total = float(np.abs(_finite_1d(raw, "first-episode rewards")).sum())
    if total == 0.0:
        raise ValueError("the first episode's rewards are all 0: no scale 10 / sum |r| exists")
    return target / total


def online_episode_rewards(states, demos: Sequence[np.ndarray], reward: str, metric="cosine"):
    """Raw rewards of one finished episode against its best-matching demo (the highest summed
    reward, as TemporalOT keeps), before the first-episode scale."""
    return best_expert_rewards(states, demos, online_labeler(reward, metric), lambda r: r)


# ===== 8. Input checks =====
def _as_states(x, name: str) -> np.ndarray:
    """A (T, d) float64 array of finite states, or a ValueError that says what is wrong."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a (T, d) array of states, got shape {x.shape}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {x.shape}): a trajectory needs >= 1 state")
    if not np.isfinite(x).all():
        rows = np.flatnonzero(~np.isfinite(x).all(axis=1))
        raise ValueError(f"{name} has NaN/inf values in rows {rows[:10].tolist()}")
    return x


def _unit_rows(x: np.ndarray, name: str) -> np.ndarray:
    """Rows scaled to norm 1; cosine distance is undefined for a zero state, so refuse it."""
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    zero = np.flatnonzero(norms[:, 0] == 0.0)
    if zero.size:
        raise ValueError(
            f"{name} rows {zero[:10].tolist()} have zero norm: cosine distance is undefined "
            "for them (use metric='euclidean' or drop those states)"
        )
    return x / norms


def _checked_unit(states, expert, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """Checked states and expert states; unit rows for cosine (Dist = 1 - x.y of unit vectors)."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of {METRICS}")
    states, expert = _as_states(states, "states"), _as_states(expert, "expert")
    d, d_e = states.shape[1], expert.shape[1]
    if d != d_e:
        raise ValueError(f"states have dimension {d} but expert states {d_e}")
    if metric == "cosine":
        return _unit_rows(states, "states"), _unit_rows(expert, "expert")
    return states, expert


def _as_int(x, name: str, minimum: int) -> int:
    """An integer >= minimum (NumPy integers too; floats and bools are refused, not truncated)."""
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    if x < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {x}")
    return int(x)


def _finite_1d(r, name: str) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    if not np.isfinite(r).all():
        raise ValueError(f"{name} has NaN/inf entries at {np.flatnonzero(~np.isfinite(r))[:10]}")
    return r


def _marginal(w, n: int, name: str) -> np.ndarray:
    w = np.full(n, 1.0 / n) if w is None else np.asarray(w, dtype=np.float64)
    if w.shape != (n,) or not np.isfinite(w).all() or (w <= 0).any():
        raise ValueError(f"marginal {name} must be {n} positive finite weights, got {w.shape}")
    return w


def _checked_cost(cost, epsilon, mask) -> tuple[np.ndarray, np.ndarray | None]:
    """Sinkhorn's inputs: finite non-empty (n, m) costs, eps > 0, a bool mask that leaves every
    row and column an allowed pair (or None)."""
    C = np.asarray(cost, dtype=np.float64)
    if C.ndim < 2 or 0 in C.shape or not np.isfinite(C).all():
        raise ValueError(f"cost must be a finite non-empty (n, m) array, got shape {C.shape}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != C.shape:
            raise ValueError(f"mask must be a bool array of shape {C.shape}, got {mask.shape}")
        if not (mask.any(axis=-1).all() and mask.any(axis=-2).all()):
            raise ValueError("mask leaves a row or column without any allowed pair")
    return C, mask


DATASET_KEYS = {  # what relabel reads from a dataset, and what each holds
    "observations": "the states, (N, S)",
    "rewards": "the true rewards, (N,)",
    "traj_bounds": "the trajectory starts, then N (e.g. [0, 1000, 2000] for two trajectories of "
    "1000 steps), as offline_data.load_dataset gives them",
}


def _checked_dataset(dataset: dict, reward: str, domain: str) -> tuple[np.ndarray, ...]:
    """relabel's inputs: observations (N, S), true rewards (N,) float64 and trajectory bounds (an
    integer array increasing strictly from 0 to N), for a known reward and domain."""
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}; choose one of {REWARDS}")
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; choose one of {DOMAINS}")
    for key, holds in DATASET_KEYS.items():
        if key not in dataset:
            raise ValueError(f"the dataset has no {key!r}: relabel needs {holds}")
    obs, bounds = np.asarray(dataset["observations"]), np.asarray(dataset["traj_bounds"])
    true_r = np.asarray(dataset["rewards"], dtype=np.float64)
    if obs.ndim != 2:
        raise ValueError(f"the dataset's observations must be (N, S), got shape {obs.shape}")
    if true_r.shape != (len(obs),):
        raise ValueError(
            f"the dataset's rewards {true_r.shape} and observations {obs.shape} differ in length: "
            f"relabel needs one reward per observation, rewards ({len(obs)},)"
        )
    if bounds.ndim != 1 or not np.issubdtype(bounds.dtype, np.integer):
        raise ValueError(
            f"traj_bounds must be a 1-D integer array, got {bounds.dtype} {bounds.shape}"
        )
    n = len(obs)
    if len(bounds) < 2 or bounds[0] != 0 or bounds[-1] != n or (np.diff(bounds) <= 0).any():
        raise ValueError(f"traj_bounds must increase strictly from 0 to {n}")
    return obs, true_r, bounds
