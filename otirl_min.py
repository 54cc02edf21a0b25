"""otirl-min: optimal-transport and optimisation-free reward labelers for inverse RL (NumPy only).

Every labeler maps a non-expert trajectory tau = (s_1..s_T) and an expert tau^e = (s^e_1..s^e_Te),
given as (T, d) and (T_e, d) arrays of states, to raw rewards r (T,), r <= 0 (paper §3-4):

  OT          r_i = -sum_j C_ij mu*_ij,   mu* = entropic OT plan, marginals 1/T and 1/T_e    (§3.1)
  TemporalOT  r_i = -sum_j C~_ij mu*_ij,  C~_ij = 1/k_c sum_h c(s_{i+h}, s^e_{j+h}),
              mu* restricted to the band |j - i| <= k_m                                    (§3.2)
  Min-Dist    r_t = -min_{s^e in tau^e} Dist(s_t, s^e)                                      (§4.1)
  Seg-match   r_t = -min_{s^e in Gamma_t} Dist(s_t, s^e), Gamma_t the t-th of T contiguous
              expert segments                                                               (§4.2)

plus the general window form W(t) of Appendix C.2, multi-expert selection (§5.3), squashing
alpha*exp(beta*r) (App. A.1) and the Gaussian smoothing of online Seg-match (App. B.1).

    >>> import numpy as np, otirl_min
    >>> r = otirl_min.seg_match_reward(np.random.rand(500, 17), np.random.rand(1000, 17))
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.special import logsumexp

METRICS = ("cosine", "euclidean")
_CHUNK_ENTRIES = 4_000_000  # rows x expert states per block of Min-Dist: ~32 MB of float64


# ===== 1. Input checks and cost functions =====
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


def _check_pair(states, expert, metric: str) -> tuple[np.ndarray, np.ndarray]:
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of {METRICS}")
    states, expert = _as_states(states, "states"), _as_states(expert, "expert")
    if states.shape[1] != expert.shape[1]:
        raise ValueError(
            f"states have dimension {states.shape[1]} but expert states {expert.shape[1]}"
        )
    return states, expert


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


def _pair_dist(x: np.ndarray, y: np.ndarray, metric: str) -> np.ndarray:
    """Dist(x_k, y_k) row by row (x, y already unit-normalised for cosine)."""
    if metric == "cosine":
        return np.clip(1.0 - np.einsum("kd,kd->k", x, y), 0.0, 2.0)
    return np.linalg.norm(x - y, axis=1)


def cost_matrix(x, y, metric: str = "cosine") -> np.ndarray:
    """(n, m) costs c(x_i, y_j). cosine: 1 - x.y/(|x||y|) in [0, 2]; euclidean: |x - y|_2."""
    x, y = _check_pair(x, y, metric)
    if metric == "cosine":
        # PAPER: OTR uses OTT's Cosine cost, 1 - x.y/(|x||y| + 1e-8), clipped to [0, 2].
        # DEVIATION: no 1e-8 ridge; zero-norm states raise instead of getting cost ~1.
        return np.clip(1.0 - _unit_rows(x, "states") @ _unit_rows(y, "expert").T, 0.0, 2.0)
    sq = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    return np.sqrt(np.maximum(sq, 0.0))


# ===== 2. Entropic optimal transport: Sinkhorn in the log domain =====
def _uniform(n: int) -> np.ndarray:
    return np.full(n, 1.0 / n)


def _marginal(w, n: int, name: str) -> np.ndarray:
    w = _uniform(n) if w is None else np.asarray(w, dtype=np.float64)
    if w.shape != (n,) or not np.isfinite(w).all() or (w <= 0).any():
        raise ValueError(f"marginal {name} must be {n} positive finite weights, got {w.shape}")
    return w


def _lse_potential(log_w, f, logits, eps: float, axis: int) -> np.ndarray:
    """Exact log-domain half step: the potential that makes the plan's marginal on `axis` w."""
    other = np.expand_dims(f, axis=-2 if axis == -1 else -1)
    return eps * (log_w - logsumexp(logits + other / eps, axis=axis))


def sinkhorn(cost, epsilon=0.01, n_iters=100, a=None, b=None, mask=None, tol=None) -> np.ndarray:
    """Entropic OT plan P = argmin <P, C> - eps H(P) s.t. P1 = a, P^T 1 = b (uniform by default).

    `cost` is (n, m), or (B, n, m) to solve B problems of the same shape at once. `mask` (bool,
    same shape) forbids the False pairs (zero mass). Each iteration updates the expert side g then
    the agent side f, as OTT and TemporalOT do, so the rows of P sum exactly to a. `tol` stops early
    once the column-marginal L1 error is below it (checked every 10 iterations).

    The potentials f, g live in the log domain; between "absorptions" the iterations run on the
    kernel K = exp((f_i + g_j - C_ij)/eps) with scalings u, v (log-stabilised Sinkhorn, Schmitzer
    2019): one matrix-vector product per half step instead of an exp per entry, and the same
    iterates as the pure log-domain algorithm. When a scaling leaves [e^-30, e^30] or a kernel sum
    underflows, it is absorbed into f, g and the half step is redone exactly with logsumexp, which
    keeps it stable at eps = 1e-3 with costs up to 2 (exp(-2000) would underflow in a plain kernel).
    """
    C = np.asarray(cost, dtype=np.float64)
    if C.ndim < 2 or 0 in C.shape or not np.isfinite(C).all():
        raise ValueError(f"cost must be a finite non-empty (n, m) array, got shape {C.shape}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    if int(n_iters) < 1:
        raise ValueError(f"n_iters must be >= 1, got {n_iters}")
    n, m = C.shape[-2:]
    a, b = _marginal(a, n, "a"), _marginal(b, m, "b")
    logits = -C / epsilon
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != C.shape:
            raise ValueError(f"mask must be a bool array of shape {C.shape}, got {mask.shape}")
        if not (mask.any(axis=-1).all() and mask.any(axis=-2).all()):
            raise ValueError("mask leaves a row or column without any allowed pair")
        logits = np.where(mask, logits, -np.inf)
    log_a, log_b = np.log(a), np.log(b)
    f = np.zeros(C.shape[:-2] + (n,))
    g = _lse_potential(log_b, f, logits, epsilon, axis=-2)  # first column half step, exact
    K = np.exp(logits + (f[..., :, None] + g[..., None, :]) / epsilon)
    u, v = np.ones_like(f), np.ones_like(g)
    for it in range(int(n_iters)):
        if it > 0:
            col = (u[..., None, :] @ K)[..., 0, :]
            if not (col > 1e-250).all():  # underflow: absorb, exact log-domain g step
                f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
                g = _lse_potential(log_b, f, logits, epsilon, axis=-2)
                K = np.exp(logits + (f[..., :, None] + g[..., None, :]) / epsilon)
                u, col = np.ones_like(f), K.sum(-2)
            v = b / col
        row = (K @ v[..., None])[..., 0]
        if not (row > 1e-250).all():  # underflow: absorb, exact log-domain f step
            f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
            f = _lse_potential(log_a, g, logits, epsilon, axis=-1)
            K = np.exp(logits + (f[..., :, None] + g[..., None, :]) / epsilon)
            v, row = np.ones_like(g), K.sum(-1)
        u = a / row
        if max(np.abs(np.log(u)).max(), np.abs(np.log(v)).max()) > 30.0:
            f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
            K = np.exp(logits + (f[..., :, None] + g[..., None, :]) / epsilon)
            u, v = np.ones_like(f), np.ones_like(g)
        if tol is not None and (it + 1) % 10 == 0:
            err = np.abs(v * (u[..., None, :] @ K)[..., 0, :] - b).sum(-1).max()
            if err < tol:
                break
    return u[..., :, None] * K * v[..., None, :]


# ===== 3. OT-based labelers: OTR and TemporalOT =====
def ot_reward(states, expert, metric="cosine", epsilon=0.01, n_iters=100) -> np.ndarray:
    """OTR (paper §3.1): r_i = -sum_j C_ij mu*_ij with uniform marginals 1/T and 1/T_e."""
    C = cost_matrix(states, expert, metric)
    # PAPER: eq. of §3.1. OTR solves with OTT (eps = 0.01 absolute, 100 iterations, log domain).
    return -(sinkhorn(C, epsilon, n_iters) * C).sum(axis=1)


def context_cost(C: np.ndarray, context: int) -> np.ndarray:
    """C~_ij = (1/k_c) sum_{h<k_c} C_{min(i+h, T-1), min(j+h, T_e-1)} (TemporalOT's clamping)."""
    if int(context) < 1:
        raise ValueError(f"context (k_c) must be >= 1, got {context}")
    T, Te = C.shape
    rows, cols = np.arange(T), np.arange(Te)
    shifted = (
        C[np.minimum(rows + h, T - 1)][:, np.minimum(cols + h, Te - 1)] for h in range(context)
    )
    return sum(shifted) / context


def band_mask(T: int, Te: int, mask_width: int) -> np.ndarray:
    """(T, T_e) bool band of half-width k_m around the diagonal of the T x T_e rectangle."""
    if int(mask_width) < 0:
        raise ValueError(f"mask_width (k_m) must be >= 0, got {mask_width}")
    i, j = np.arange(T)[:, None], np.arange(Te)[None, :]
    # PAPER: M_ij = 1 iff |i - j| <= k_m, for T = T_e (TemporalOT's square mask).
    # DEVIATION: the paper applies TemporalOT offline, where T != T_e, without saying how. We follow
    # the rectangle's diagonal, |j - i T_e/T| <= k_m, and add the pairs whose time intervals
    # [i/T, (i+1)/T) and [j/T_e, (j+1)/T_e) overlap (the north-west-corner coupling), so a coupling
    # always exists, even when T_e/T > 2 k_m + 1. For T = T_e this is exactly TemporalOT's band.
    band = np.abs(j * T - i * Te) <= mask_width * T
    overlap = (i * Te < (j + 1) * T) & (j * T < (i + 1) * Te)
    return band | overlap


def temporal_ot_reward(
    states, expert, metric="cosine", context=3, mask_width=10, epsilon=0.01, n_iters=100
) -> np.ndarray:
    """TemporalOT (paper §3.2): context cost, band-masked Sinkhorn, r_i = -sum_j C~_ij mu*_ij."""
    C = context_cost(cost_matrix(states, expert, metric), context)
    mask = band_mask(*C.shape, mask_width)
    # PAPER: TemporalOT's defaults: k_c = 3, k_m = 10, eps = 0.01, 100 iterations.
    return -(sinkhorn(C, epsilon, n_iters, mask=mask) * C).sum(axis=1)


# ===== 4. Optimisation-free labelers: Min-Dist, Seg-match, windows =====
def min_dist_reward(states, expert, metric="cosine", method="brute") -> np.ndarray:
    """Min-Dist (paper §4.1): r_t = -min_{s^e in tau^e} Dist(s_t, s^e).

    method "brute": blocks of rows against all expert states (never a full T x T_e matrix);
    "kdtree": scipy's cKDTree over expert states (App. C.1, O(T log T_e)), fast when d is small.
    For cosine both search unit vectors, where |x - y|^2 = 2 cos-distance keeps the order.
    """
    states, expert = _check_pair(states, expert, metric)
    if metric == "cosine":
        states, expert = _unit_rows(states, "states"), _unit_rows(expert, "expert")
    if method == "kdtree":
        d, _ = cKDTree(expert).query(states, k=1)
        return -(0.5 * d * d if metric == "cosine" else d)
    if method != "brute":
        raise ValueError(f"unknown method {method!r}; choose 'brute' or 'kdtree'")
    rows = max(1, _CHUNK_ENTRIES // len(expert))
    out = np.empty(len(states))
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
    (1-based, inclusive); the first l segments are one state longer. For t > T_e (T > T_e) the
    segment is the last expert state.
    """
    if int(T) < 1 or int(Te) < 1:
        raise ValueError(f"T and T_e must be >= 1, got T={T}, T_e={Te}")
    q, rem = divmod(Te, T)  # rem is the paper's l
    k = np.arange(T)  # k = t - 1
    start = k * q + np.minimum(k, rem)
    end = (k + 1) * q + np.minimum(k + 1, rem)
    past = k >= Te  # only when T > T_e: q = 0, l = T_e, so these segments would be empty
    start[past], end[past] = Te - 1, Te
    return np.stack([start, end], axis=1)


def _window_min_dist(states, expert, bounds: np.ndarray, metric: str) -> np.ndarray:
    """min_{j in [start_t, end_t)} Dist(s_t, s^e_j) for every t, in O(sum of window sizes * d)."""
    lengths = bounds[:, 1] - bounds[:, 0]
    agent_idx = np.repeat(np.arange(len(states)), lengths)
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    expert_idx = np.repeat(bounds[:, 0], lengths) + offsets
    d = _pair_dist(states[agent_idx], expert[expert_idx], metric)
    return np.minimum.reduceat(d, np.cumsum(lengths) - lengths)


def _checked_unit(states, expert, metric):
    states, expert = _check_pair(states, expert, metric)
    if metric == "cosine":
        return _unit_rows(states, "states"), _unit_rows(expert, "expert")
    return states, expert


def seg_match_reward(states, expert, metric="cosine") -> np.ndarray:
    """Seg-match (paper §4.2): r_t = -min_{s^e in Gamma_t} Dist(s_t, s^e), O(T d) overall."""
    states, expert = _checked_unit(states, expert, metric)
    return -_window_min_dist(states, expert, segment_bounds(len(states), len(expert)), metric)


def window_reward(states, expert, a: int, b: float, c: int, metric="cosine") -> np.ndarray:
    """General window form (App. C.2): r_t = -min_{s^e in W(t)} Dist(s_t, s^e),
    W(t) = {s^e_j : j in [floor(b t) - a, floor(b t) + c] cap [1, T_e]} (t, j 1-based).

    PAPER: beyond the horizon W(t) = {s^e_{T_e}}; we apply this when the window lies past T_e
    (floor(b t) - a > T_e), which is the paper's t > T_e for Seg-match-like strides and keeps
    Min-Dist (b = 0, a = 0, c = T_e) a special case for any T. Seg-match is (a, b, c) =
    (n - 1, n, 0) when T_e = n T and (0, 1, 0) when T >= T_e; for other T_e mod T its segments
    have t-dependent bounds that constant a, c cannot express.
    """
    if a < 0 or c < 0 or b < 0:
        raise ValueError(f"a, b, c must be non-negative, got a={a}, b={b}, c={c}")
    states, expert = _checked_unit(states, expert, metric)
    Te = len(expert)
    center = np.floor(b * np.arange(1, len(states) + 1)).astype(np.int64)
    lo, hi = np.maximum(center - a, 1), np.minimum(center + c, Te)
    past = lo > Te
    lo[past], hi[past] = Te, Te
    return -_window_min_dist(states, expert, np.stack([lo - 1, hi], axis=1), metric)


LABELERS: dict[str, Callable[..., np.ndarray]] = {
    "ot": ot_reward,
    "temporalOT": temporal_ot_reward,
    "minDist": min_dist_reward,
    "segMatch": seg_match_reward,
}


# ===== 5. Post-processing: squashing, multiple experts, smoothing =====
def squash(r, alpha: float = 1.0, beta: float = 1.0) -> np.ndarray:
    """alpha * exp(beta * r) (App. A.1): maps raw rewards r <= 0 into (0, alpha]."""
    return alpha * np.exp(beta * np.asarray(r, dtype=np.float64))


def best_expert_rewards(
    states,
    experts: Sequence[np.ndarray],
    labeler: Callable[[np.ndarray, np.ndarray], np.ndarray],
    squash_fn: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """Label against every expert and keep the squashed rewards with the highest return.

    PAPER: §5.3 / OTR's aggregate_top_k with k = 1: rewards of one expert, never averaged.
    """
    if len(experts) == 0:
        raise ValueError("best_expert_rewards needs at least one expert trajectory")
    best, best_return = None, -np.inf
    for expert in experts:
        r = squash_fn(labeler(states, expert))
        if r.sum() > best_return:
            best, best_return = r, r.sum()
    return best


def gaussian_smooth(r, std: float = 0.5, radius: int | None = None) -> np.ndarray:
    """Gaussian-kernel smoothing of an episode's rewards (App. B.1: std 0.5, radius T/2).

    The edges are reflected (scipy's default) so that the first and last steps are not pulled to 0.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f"rewards must be a non-empty 1-D array, got shape {r.shape}")
    if not std > 0:
        raise ValueError(f"std must be > 0, got {std}")
    radius = len(r) // 2 if radius is None else int(radius)
    return gaussian_filter1d(r, sigma=std, radius=radius) if radius > 0 else r.copy()
