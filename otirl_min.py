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
Sections 6-7 are the offline data path shared by iql.py: D4RL/Minari/local datasets read with h5py
as OTR read them (`load_dataset`), their evaluation envs and scores, and `relabel`, which turns a
dataset's true rewards into the paper's post-processed IRL rewards (§5.1, App. A.1).

    >>> import numpy as np, otirl_min
    >>> r = otirl_min.seg_match_reward(np.random.rand(500, 17), np.random.rand(1000, 17))
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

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


def _checked_unit(states, expert, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """_check_pair, then unit rows for cosine (where Dist is 1 - x.y of the unit vectors)."""
    states, expert = _check_pair(states, expert, metric)
    if metric == "cosine":
        return _unit_rows(states, "states"), _unit_rows(expert, "expert")
    return states, expert


def _pair_dist(x: np.ndarray, y: np.ndarray, metric: str) -> np.ndarray:
    """Dist(x_k, y_k) row by row (x, y already unit-normalised for cosine)."""
    if metric == "cosine":
        return np.clip(1.0 - np.einsum("kd,kd->k", x, y), 0.0, 2.0)
    return np.linalg.norm(x - y, axis=1)


def cost_matrix(x, y, metric: str = "cosine") -> np.ndarray:
    """(n, m) costs c(x_i, y_j). cosine: 1 - x.y/(|x||y|) in [0, 2]; euclidean: |x - y|_2."""
    x, y = _checked_unit(x, y, metric)
    if metric == "cosine":
        # PAPER: OTR uses OTT's Cosine cost, 1 - x.y/(|x||y| + 1e-8), clipped to [0, 2].
        # DEVIATION: no 1e-8 ridge; zero-norm states raise instead of getting cost ~1.
        return np.clip(1.0 - x @ y.T, 0.0, 2.0)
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


def _kernel(logits, f, g, eps: float) -> np.ndarray:
    """K_ij = exp((f_i + g_j - C_ij) / eps), the plan before the scalings u, v."""
    return np.exp(logits + (f[..., :, None] + g[..., None, :]) / eps)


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
    K = _kernel(logits, f, g, epsilon)
    u, v = np.ones_like(f), np.ones_like(g)
    for it in range(int(n_iters)):
        if it > 0:
            col = (u[..., None, :] @ K)[..., 0, :]
            if not (col > 1e-250).all():  # underflow: absorb, exact log-domain g step
                f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
                g = _lse_potential(log_b, f, logits, epsilon, axis=-2)
                K = _kernel(logits, f, g, epsilon)
                u, col = np.ones_like(f), K.sum(-2)
            v = b / col
        row = (K @ v[..., None])[..., 0]
        if not (row > 1e-250).all():  # underflow: absorb, exact log-domain f step
            f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
            f = _lse_potential(log_a, g, logits, epsilon, axis=-1)
            K = _kernel(logits, f, g, epsilon)
            v, row = np.ones_like(g), K.sum(-1)
        u = a / row
        if max(np.abs(np.log(u)).max(), np.abs(np.log(v)).max()) > 30.0:
            f, g = f + epsilon * np.log(u), g + epsilon * np.log(v)
            K = _kernel(logits, f, g, epsilon)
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
    states, expert = _checked_unit(states, expert, metric)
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


# ===== 6. Offline datasets =====
# The paper's offline experiments (§5.1) start from D4RL datasets: 9 MuJoCo-v2, 8 Adroit-v1 and 6
# AntMaze-v2 ones. We read D4RL's HDF5 files with h5py only (no d4rl, gym or mujoco-py) and rebuild
# `d4rl.qlearning_dataset` as OTR used it. Optional packages (h5py, gymnasium, minari) are imported
# where they are used, so the labelers above import with NumPy and SciPy only.

D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/"


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """What one dataset id resolves to: the file, its evaluation env and its reference returns."""

    name: str
    domain: str  # "mujoco" | "adroit" | "antmaze"
    env_name: str  # gymnasium id used for evaluation
    ref_min: float  # returns of normalized score 0 and 100 (D4RL's, or Minari's metadata)
    ref_max: float
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    filename: str | None  # file name in dataset_dir(); None for Minari datasets
    url: str | None  # official D4RL download URL; None for local and Minari datasets
    minari_id: str | None = None  # set for datasets read from the local Minari store


# env: (domain, gymnasium evaluation id, obs dim, act dim, horizon = d4rl's max_episode_steps).
ENVS = {
    "hopper": ("mujoco", "Hopper-v5", 11, 3, 1000),
    "halfcheetah": ("mujoco", "HalfCheetah-v5", 17, 6, 1000),
    "walker2d": ("mujoco", "Walker2d-v5", 17, 6, 1000),
    "pen": ("adroit", "AdroitHandPen-v1", 45, 24, 100),
    "door": ("adroit", "AdroitHandDoor-v1", 39, 28, 200),
    "hammer": ("adroit", "AdroitHandHammer-v1", 46, 26, 200),
    "relocate": ("adroit", "AdroitHandRelocate-v1", 39, 30, 200),
    # DEVIATION: gymnasium-robotics' AntMaze samples goal/reset cells and centres the map at (0, 0)
    # with y up, while D4RL evaluated one fixed goal with the start cell at the origin. Minari's
    # regenerated AntMaze data live in the gymnasium-robotics frame; D4RL's files do not.
    "antmaze-umaze": ("antmaze", "AntMaze_UMaze-v4", 29, 8, 700),
    "antmaze-umaze-diverse": ("antmaze", "AntMaze_UMaze-v4", 29, 8, 700),
    "antmaze-medium-play": ("antmaze", "AntMaze_Medium-v4", 29, 8, 1000),
    "antmaze-medium-diverse": ("antmaze", "AntMaze_Medium_Diverse_GR-v4", 29, 8, 1000),
    "antmaze-large-play": ("antmaze", "AntMaze_Large-v4", 29, 8, 1000),
    "antmaze-large-diverse": ("antmaze", "AntMaze_Large_Diverse_GR-v4", 29, 8, 1000),
}
# PAPER/D4RL: REF_MIN/MAX_SCORE of d4rl/infos.py (v1/v2 MuJoCo copy the -random-v0 entries, Adroit
# v1 copies -human-v0); every AntMaze set is 0..1 (success).
D4RL_REF = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
    **{k: (0.0, 1.0) for k in ENVS if k.startswith("antmaze")},
}

# D4RL id -> (env, path under D4RL_URL); the file keeps D4RL's own name (the last part of the URL).
_MAZE = "Ant_maze_{}_noisy_multistart_{}_multigoal_{}_sparse"
_ANTMAZE = {  # PAPER/D4RL: umaze False/False, *-play True/False, *-diverse True/True
    "antmaze-umaze": ("u-maze", False, False),
    "antmaze-umaze-diverse": ("u-maze", True, True),
    "antmaze-medium-play": ("big-maze", True, False),
    "antmaze-medium-diverse": ("big-maze", True, True),
    "antmaze-large-play": ("hardest-maze", True, False),
    "antmaze-large-diverse": ("hardest-maze", True, True),
}
_MUJOCO_SETS = ("random", "medium", "medium-replay", "medium-expert", "expert")
_ADROIT = ("pen", "door", "hammer", "relocate")
D4RL_FILES = {
    **{
        f"{e}-{s}-v2": (e, f"gym_mujoco_v2/{e}_{s.replace('-', '_')}-v2.hdf5")
        for e in ("hopper", "halfcheetah", "walker2d")
        for s in _MUJOCO_SETS
    },
    **{
        f"{e}-{s}-v1": (e, f"hand_dapg_v1/{e}-{s}-v1.hdf5")
        for e in _ADROIT
        for s in ("human", "cloned", "expert")
    },
    # v0 Adroit / AntMaze: the versions OTR's own sweeps used.
    **{f"{e}-human-v0": (e, f"hand_dapg/{e}-v0_demos_clipped.hdf5") for e in _ADROIT},
    **{f"{e}-cloned-v0": (e, f"hand_dapg/{e}-demos-v0-bc-combined.hdf5") for e in _ADROIT},
    **{f"{k}-v2": (k, f"ant_maze_v2/{_MAZE.format(*m)}_fixed.hdf5") for k, m in _ANTMAZE.items()},
    **{f"{k}-v0": (k, f"ant_maze_new/{_MAZE.format(*m)}.hdf5") for k, m in _ANTMAZE.items()},
}
# The paper's table names datasets without a version: "hopper-medium" is hopper-medium-v2, etc.
_ALIASES = {k.rsplit("-", 1)[0]: k for k in D4RL_FILES if k.endswith(("-v2", "-v1"))}
# make_dataset.py writes these D4RL-format files itself (no download possible).
LOCAL_IDS = [f"{e}-{s}-local" for e in ("hopper", "halfcheetah", "walker2d") for s in _MUJOCO_SETS]
# Minari id -> env. MuJoCo sets were regenerated on the v5 envs (not D4RL's data, no
# medium-replay/-expert); Adroit and AntMaze are D4RL ports (AntMaze regenerated).
MINARI_IDS = {
    **{
        f"mujoco/{e}/{s}-v0": e
        for e in ("hopper", "halfcheetah", "walker2d")
        for s in ("simple", "medium", "expert")
    },
    **{f"D4RL/{e}/{s}-v2": e for e in _ADROIT for s in ("human", "cloned", "expert")},
    **{f"D4RL/antmaze/{k[8:]}-v1": k for k in _ANTMAZE},
}


def dataset_dir() -> Path:
    """Where D4RL files live: $D4RL_DATASET_DIR, else ~/.d4rl/datasets (d4rl's own default)."""
    return Path(os.environ.get("D4RL_DATASET_DIR", "~/.d4rl/datasets")).expanduser()


def _info(name: str, env: str, filename=None, url=None, minari_id=None) -> DatasetInfo:
    domain, env_name, obs_dim, act_dim, horizon = ENVS[env]
    ref_min, ref_max = D4RL_REF[env]
    return DatasetInfo(
        name,
        domain,
        env_name,
        ref_min,
        ref_max,
        obs_dim,
        act_dim,
        horizon,
        filename,
        url,
        minari_id,
    )


def _minari_refs(info: DatasetInfo) -> DatasetInfo:
    """Use the ref_min_score / ref_max_score of a local Minari dataset's metadata when present."""
    try:
        from minari.storage import get_dataset_path

        meta_file = Path(get_dataset_path(info.minari_id)) / "data" / "metadata.json"
        meta = json.loads(meta_file.read_text())
    except (ImportError, OSError, ValueError):
        return info
    if meta.get("ref_min_score") is None or meta.get("ref_max_score") is None:
        # DEVIATION: without Minari reference scores the normalized score falls back to D4RL's
        # references of the same env, which do not strictly apply to regenerated MuJoCo data.
        return info
    return dataclasses.replace(
        info, ref_min=float(meta["ref_min_score"]), ref_max=float(meta["ref_max_score"])
    )


def dataset_info(env: str) -> DatasetInfo:
    """Resolve a dataset id (D4RL, version-less alias, "-local" or Minari) to its DatasetInfo."""
    name = _ALIASES.get(env, env)
    if name in D4RL_FILES:
        key, rel = D4RL_FILES[name]
        return _info(name, key, filename=rel.rsplit("/", 1)[1], url=D4RL_URL + rel)
    if name in LOCAL_IDS:
        return _info(name, name.split("-", 1)[0], filename=f"{name}.hdf5")
    if name in MINARI_IDS:
        return _minari_refs(_info(name, MINARI_IDS[name], minari_id=name))
    known = sorted(D4RL_FILES) + LOCAL_IDS + sorted(MINARI_IDS)
    raise ValueError(
        f"unknown dataset id {env!r}; known ids (D4RL ones also without the version, e.g. "
        f"hopper-medium-replay): {', '.join(known)}"
    )


def normalized_score(info: DatasetInfo, mean_return: float) -> float:
    """PAPER/D4RL: 100 (R - REF_MIN) / (REF_MAX - REF_MIN)."""
    return 100.0 * (mean_return - info.ref_min) / (info.ref_max - info.ref_min)


def _download(url: str, dest: Path, timeout: float = 5.0) -> str | None:
    """Try once to fetch `url` to `dest`; return None on success, else the reason it failed."""
    import urllib.request

    tmp = dest.with_name(dest.name + ".part")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        with (
            urllib.request.urlopen(url, timeout=timeout) as src,
            open(tmp, "wb") as out,
        ):
            while chunk := src.read(1 << 20):
                out.write(chunk)
        tmp.replace(dest)
        return None
    except Exception as e:  # noqa: BLE001  (any network/disk failure means "not available")
        tmp.unlink(missing_ok=True)
        return f"{type(e).__name__}: {e}"


def _find_file(info: DatasetInfo) -> Path:
    folder = dataset_dir()
    file = folder / info.filename
    if file.exists():
        return file
    where = f"{folder} ($D4RL_DATASET_DIR, else ~/.d4rl/datasets)"
    if info.url is None:  # a "-local" id: only make_dataset.py can produce it
        raise FileNotFoundError(
            f"dataset file {info.filename!r} not found in {where}. Build it with: "
            f"python make_dataset.py --env {info.name}  (or pass --dataset PATH)"
        )
    reason = _download(info.url, file)
    if reason is None:
        return file
    env, dset = info.name.split("-", 1)[0], info.name.split("-", 1)[1].rsplit("-", 1)[0]
    local = f"{env}-{dset}-local" if f"{env}-{dset}-local" in LOCAL_IDS else None
    build = f"python make_dataset.py --env {local or 'hopper-medium-replay-local'}" + (
        "" if local else " (make_dataset.py builds MuJoCo datasets only)"
    )
    raise FileNotFoundError(
        f"dataset file {info.filename!r} for {info.name!r} not found in {where}, and the "
        f"download from {info.url} failed ({reason}). Put the file there, pass --dataset PATH "
        f"to any D4RL-format HDF5 file, or build a local D4RL-format dataset: {build}"
    )


_REQUIRED = ("observations", "actions", "rewards", "terminals")


def _read_hdf5(file: Path, info: DatasetInfo) -> dict[str, np.ndarray]:
    """The D4RL arrays of `file` that the q-learning conversion needs, checked against `info`."""
    import h5py

    need = _REQUIRED + (("infos/goal",) if info.domain == "antmaze" else ())
    try:
        with h5py.File(file, "r") as f:
            keys = []
            f.visit(lambda k: keys.append(k) if isinstance(f[k], h5py.Dataset) else None)
            missing = [k for k in need if k not in keys]
            if missing:
                raise ValueError(
                    f"{file}: missing D4RL keys {missing} (needs {list(need)}, has {sorted(keys)})"
                )
            raw = {k: f[k][()] for k in (*need, "timeouts") if k in keys}
    except OSError as e:
        raise ValueError(
            f"{file} is not a readable HDF5 file ({e}): truncated or corrupt, e.g. an interrupted "
            "download. Delete it and download or build it again."
        ) from e
    obs, act = raw["observations"], raw["actions"]
    n = len(obs)
    if obs.ndim != 2 or n < 2:
        raise ValueError(f"{file}: observations must be (N >= 2, obs_dim), got {obs.shape}")
    if obs.shape[1] != info.obs_dim:
        raise ValueError(
            f"{file}: observations have {obs.shape[1]} dims but {info.name} (env {info.env_name}) "
            f"has {info.obs_dim}: wrong file for this --env?"
        )
    if act.shape != (n, info.act_dim):
        raise ValueError(
            f"{file}: actions must be ({n}, {info.act_dim}) for {info.name}, got {act.shape}"
        )
    for k in ("rewards", "terminals", "timeouts"):
        if k in raw:
            raw[k] = raw[k].reshape(-1) if raw[k].size == n else raw[k]
            if raw[k].shape != (n,):
                raise ValueError(f"{file}: {k} must have shape ({n},), got {raw[k].shape}")
    if "infos/goal" in raw and raw["infos/goal"].shape != (n, 2):
        raise ValueError(f"{file}: infos/goal must be ({n}, 2), got {raw['infos/goal'].shape}")
    for k in ("observations", "actions", "rewards"):
        bad = int((~np.isfinite(raw[k])).sum())
        if bad:
            raise ValueError(f"{file}: {k} has {bad} NaN/inf entries")
    return raw


def _horizon_finals(terminals: np.ndarray, horizon: int) -> np.ndarray:
    """Files without `timeouts`: d4rl's step counter, a final step where it reaches horizon - 1.

    d4rl resets the counter to 0 at a final step (skipped) and at a terminal, but then counts the
    terminal's own row, so an episode after a terminal starts at 1 (a d4rl quirk, kept).
    """
    n = len(terminals)
    final, term_idx = np.zeros(n - 1, dtype=bool), np.flatnonzero(terminals[:-1])
    s, c = 0, 0  # first row of the episode and the counter there
    while s < n - 1:  # one iteration per episode
        f = s + horizon - 1 - c  # the row where the counter reaches horizon - 1
        k = np.searchsorted(term_idx, s)
        if k < len(term_idx) and term_idx[k] < f:
            s, c = term_idx[k] + 1, 1  # a real terminal ends the episode first (and is kept)
            continue
        if f < n - 1:
            final[f] = True
        s, c = f + 1, 0
    return final


def qlearning_dataset(raw: dict, domain: str, horizon: int = 1000) -> dict[str, np.ndarray]:
    """D4RL `qlearning_dataset(terminate_on_end=False)` as OTR used it, vectorised, plus
    "next_actions" (ReBRAC) and "traj_bounds" (IQL/OTR's trajectory split).

    PAPER/OTR (otr/dataset_utils.py): for each row i < N-1 (the last sample is always dropped),
    skip it if it is a final step (`timeouts[i]`; AntMaze: infos/goal[i] != infos/goal[i+1], the
    timeout fix), else keep (s_i, a_i, r_i, s_{i+1}, a_{i+1}, terminals[i]), where s_{i+1} =
    observations[i+1] as d4rl builds it (the file's next_observations is ignored). A trajectory
    ends after kept row k when |s_{k+1} - next_s_k| > 1e-6 or terminals[k] (and at the end).
    """
    obs, act = raw["observations"], raw["actions"]
    rew, term = raw["rewards"], raw["terminals"].astype(bool)
    if domain == "antmaze" and "infos/goal" in raw:
        goal = raw["infos/goal"]
        final = (goal[:-1] != goal[1:]).any(axis=1)
    elif "timeouts" in raw:
        final = raw["timeouts"][:-1].astype(bool)
    else:
        final = _horizon_finals(term, horizon)
    i = np.flatnonzero(~final)  # kept rows, all < N - 1
    if len(i) == 0:
        raise ValueError("no transitions left after dropping timeouts and the last sample")
    out = {
        "observations": obs[i].astype(np.float32),
        "actions": act[i].astype(np.float32),
        "next_observations": obs[i + 1].astype(np.float32),
        "next_actions": act[i + 1].astype(np.float32),
        "rewards": rew[i].astype(np.float32),
        "terminals": term[i].astype(np.float32),
    }
    gap = np.linalg.norm(out["observations"][1:] - out["next_observations"][:-1], axis=1)
    done = np.append((gap > 1e-6) | (out["terminals"][:-1] == 1.0), True)
    out["traj_bounds"] = np.concatenate([[0], np.flatnonzero(done) + 1]).astype(np.int64)
    return out


def _load_minari(info: DatasetInfo) -> dict[str, np.ndarray]:
    """A Minari dataset from the local store, flattened to D4RL rows, then qlearning_dataset.

    Minari records episodes explicitly, so an episode's last step is a timeout unless it
    terminated (d4rl semantics then drop it); the AntMaze goal-change heuristic is not needed.
    PAPER: AntMaze observations = achieved_goal (xy) ⊕ observation (27), D4RL's 29-dim layout.
    """
    try:
        import minari
    except ImportError as e:
        raise ImportError(f"{info.name} needs minari: pip install 'minari==0.5.4'") from e
    try:
        ds = minari.load_dataset(info.minari_id)
    except FileNotFoundError as e:
        raise FileNotFoundError(
            f"Minari dataset {info.minari_id!r} is not in the local Minari store "
            f"($MINARI_DATASETS_PATH, default ~/.minari/datasets): {e}. Download it where there is "
            f"internet (`pip install 'minari[hf]'; minari download {info.minari_id}`), or build a "
            "local D4RL-format dataset: python make_dataset.py --env hopper-medium-replay-local"
        ) from e
    cols = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    for ep in ds.iterate_episodes():
        o = ep.observations
        if isinstance(o, dict):
            o = np.concatenate([o["achieved_goal"], o["observation"]], axis=1)
        t = len(ep.actions)
        ends = np.zeros(t, dtype=bool)
        ends[-1] = True
        cols["observations"].append(o[:t])
        cols["actions"].append(ep.actions)
        cols["rewards"].append(ep.rewards)
        cols["terminals"].append(np.asarray(ep.terminations, dtype=bool))
        cols["timeouts"].append(ends & ~np.asarray(ep.terminations, dtype=bool))
    raw = {k: np.concatenate(v) for k, v in cols.items()}
    if raw["observations"].shape[1] != info.obs_dim:
        raise ValueError(
            f"{info.minari_id}: observations have {raw['observations'].shape[1]} dims but "
            f"{info.env_name} has {info.obs_dim}"
        )
    return qlearning_dataset(raw, "minari", info.max_episode_steps)


def load_dataset(env: str, path: str | None = None) -> dict[str, np.ndarray]:
    """q-learning dataset of `env` (see qlearning_dataset); `path`: any D4RL-format HDF5 file."""
    info = dataset_info(env)
    if path is None and info.minari_id is not None:
        return _load_minari(info)
    if path is not None and not Path(path).exists():
        raise FileNotFoundError(f"--dataset {path}: no such file")
    file = Path(path) if path is not None else _find_file(info)
    return qlearning_dataset(_read_hdf5(file, info), info.domain, info.max_episode_steps)


def make_env(info: DatasetInfo, seed: int | None = None):
    """The gymnasium evaluation env of a dataset; AntMaze obs flattened to achieved_goal ⊕ obs."""
    import gymnasium as gym

    kwargs = {}
    if info.domain in ("adroit", "antmaze"):
        try:
            import gymnasium_robotics
        except ImportError as e:
            raise ImportError(
                f"{info.env_name} needs gymnasium-robotics: pip install 'gymnasium-robotics==1.4.2'"
            ) from e
        gym.register_envs(gymnasium_robotics)
    if info.domain == "antmaze":
        # PAPER/D4RL: an AntMaze return is 1 on success, 0 else (REF 0..1): stop at the goal.
        kwargs["continuing_task"] = False
    env = gym.make(info.env_name, max_episode_steps=info.max_episode_steps, **kwargs)
    if info.domain == "antmaze":
        space = env.observation_space
        low = np.concatenate([space["achieved_goal"].low, space["observation"].low])
        high = np.concatenate([space["achieved_goal"].high, space["observation"].high])
        env = gym.wrappers.TransformObservation(
            env,
            lambda o: np.concatenate([o["achieved_goal"], o["observation"]]),
            gym.spaces.Box(low, high, dtype=np.float64),
        )
    if env.observation_space.shape != (info.obs_dim,):
        raise ValueError(
            f"{info.env_name} observations have shape {env.observation_space.shape}, but dataset "
            f"{info.name} has {info.obs_dim} dims"
        )
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


# ===== 7. Relabeling pipeline =====
# PAPER §5.1 / App. A.1, OTR's train_offline.py: drop the true rewards, take the top-K trajectories
# of the same dataset as experts, relabel every trajectory with the best expert's squashed rewards,
# then rescale by 1000 / (max - min relabeled trajectory return) and add the domain's bias.
REWARDS = ("oracle", *LABELERS)


def _traj_returns(r: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    return np.add.reduceat(np.asarray(r, dtype=np.float64), bounds[:-1])


def select_experts(dataset: dict, info: DatasetInfo, n_experts: int = 1) -> np.ndarray:
    """Indices of the top-K trajectories by true return, best first.

    PAPER/OTR: AntMaze ranks by return / (1e-4 + |xy of the first observation|): trajectories that
    succeed and start near the origin. (OTR uses np.argpartition, i.e. the same set, unordered.)
    """
    bounds = dataset["traj_bounds"]
    score = _traj_returns(dataset["rewards"], bounds)
    if info.domain == "antmaze":
        score = score / (1e-4 + np.linalg.norm(dataset["observations"][bounds[:-1], :2], axis=1))
    if not 1 <= n_experts <= len(score):
        raise ValueError(f"n_experts must be in [1, {len(score)}] (trajectories), got {n_experts}")
    return np.argsort(-score, kind="stable")[:n_experts]


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic)


def _squash_fn(reward: str, T: int, S: int, antmaze: bool) -> Callable[[np.ndarray], np.ndarray]:
    """The squashing of App. A.1 / Table 3 for one trajectory of length T (S: obs dim).

    PAPER (Table 3): OT and TemporalOT use 5 exp(5 T r / S) with T = 1000, OTR's episode_length
    (AntMaze: beta = 1 and no /S, OTR's normalize_by_atom=False); Seg-match and Min-Dist exp(r).
    How T relates to OTR's padding: OTR pads the trajectory and the expert to 1000 atoms with zeros,
    gives every real atom mass 1/1000 (padding 0), and its last Sinkhorn update makes each plan row
    sum to exactly 1/1000. So OTR's T r_i = -1000 sum_j C_ij P_ij is minus the plan-weighted mean
    cost of state i, for any trajectory length n. Our Sinkhorn gives the n real atoms mass 1/n (rows
    sum exactly to 1/n), so we multiply by T = n, the trajectory's own length: -n r_i is the same
    mean cost. For full MuJoCo episodes n = 999 ~ 1000; the literal constant 1000 with 1/n masses
    would sharpen the exponent by 1000/n (5-10x for Adroit's 100-200-step episodes).
    DEVIATION: the remaining difference is the expert side. OTR's masses n/1000 and m/1000 differ
    when n != m, so only its rows are exact (unbalanced columns); we solve the balanced problem
    (columns sum to 1/m). For n = m both plans are the same.
    """
    if reward in ("ot", "temporalOT"):
        beta = 1.0 if antmaze else 5.0 / S
        return lambda raw: squash(T * raw, alpha=5.0, beta=beta)
    return lambda raw: squash(raw, alpha=1.0, beta=1.0)


def _label_all(obs, bounds, experts, reward, metric, antmaze, verbose) -> np.ndarray:
    """Squashed rewards of every trajectory against its best-matching expert (K >= 1)."""
    S, lengths, t0 = obs.shape[1], np.diff(bounds), time.perf_counter()
    labeler = functools.partial(LABELERS[reward], metric=metric)
    if reward == "minDist":
        # Min-Dist labels each state on its own, so all N states go against each expert in one
        # chunked pass; the best expert per trajectory (highest squashed return, first on ties)
        # is then what best_expert_rewards picks one trajectory at a time.
        cand = np.stack([_squash_fn(reward, 0, S, antmaze)(labeler(obs, e)) for e in experts])
        best = np.argmax(np.add.reduceat(cand, bounds[:-1], axis=1), axis=0)
        return cand[np.repeat(best, lengths), np.arange(len(obs))]
    r = np.empty(len(obs))
    for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        fn = _squash_fn(reward, hi - lo, S, antmaze)
        r[lo:hi] = best_expert_rewards(obs[lo:hi], experts, labeler, fn)
        slow = time.perf_counter() - t0 > 5.0  # progress only for long runs
        if verbose and slow and (k + 1) % max(1, len(lengths) // 10) == 0:
            elapsed = time.perf_counter() - t0
            print(f"[relabel]   {k + 1}/{len(lengths)} trajectories, {elapsed:.1f} s", flush=True)
    return r


def _print_report(stats: dict, reward: str, metric: str, info: DatasetInfo, lengths) -> None:
    print(
        f"[relabel] {reward} ({metric}, K={max(1, len(stats['expert_indices']))}) on {info.name}: "
        f"{len(lengths)} trajectories, {lengths.sum()} transitions labeled in "
        f"{stats['labeling_seconds']:.2f} s"
    )
    for j, k in enumerate(stats["expert_indices"]):
        print(
            f"[relabel]   expert {j + 1}: trajectory #{k}, length {lengths[k]}, "
            f"true return {stats['true_returns'][k]:.1f}"
        )
    if stats["constant_returns"]:
        print("[relabel]   WARNING: all trajectories have the same return; scale set to 1")
    print(
        f"[relabel]   scale {stats['scale']:.4g}, bias {stats['bias']:g}; Spearman rho(relabeled, "
        f"true trajectory returns) = {stats['spearman']:.3f} "
        f"(per-step means: {stats['spearman_per_step']:.3f})"
    )


def relabel(
    dataset: dict,
    reward: str,
    info: DatasetInfo,
    n_experts: int = 1,
    metric: str = "cosine",
    verbose: bool = True,
) -> tuple[np.ndarray, dict]:
    """Per-transition rewards (N,) float32 for `dataset` after squash, scale and bias, and stats.

    reward: "oracle" (the true rewards, OTR's use_dataset_reward scaling) or a LABELERS name.
    """
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}; choose one of {REWARDS}")
    obs, bounds = dataset["observations"], np.asarray(dataset["traj_bounds"])
    n, lengths = len(obs), np.diff(bounds)
    if bounds[0] != 0 or bounds[-1] != n or (lengths <= 0).any():
        raise ValueError(f"traj_bounds must increase strictly from 0 to {n}")
    antmaze = info.domain == "antmaze"
    true_returns = _traj_returns(dataset["rewards"], bounds)
    stats = {"expert_indices": [], "expert_lengths": [], "expert_returns": []}
    t0 = time.perf_counter()
    if reward == "oracle":
        # PAPER/OTR use_dataset_reward=True: AntMaze r - 1; others r * 1000 / (max - min return).
        r = np.asarray(dataset["rewards"], dtype=np.float64)
    else:
        idx = select_experts(dataset, info, n_experts)
        stats["expert_indices"] = idx.tolist()
        stats["expert_lengths"] = lengths[idx].tolist()
        stats["expert_returns"] = true_returns[idx].tolist()
        experts = [obs[bounds[k] : bounds[k + 1]] for k in idx]
        r = _label_all(obs, bounds, experts, reward, metric, antmaze, verbose)
    seconds = time.perf_counter() - t0
    returns = _traj_returns(r, bounds)
    spread = returns.max() - returns.min()
    # PAPER App. A.1: scale 1000 / (max_return - min_return) over the (relabeled) trajectories,
    # bias -2 for AntMaze, 0 otherwise; OTR's oracle on AntMaze: scale 1, bias -1.
    scale = 1.0 if (reward == "oracle" and antmaze) or spread <= 0 else 1000.0 / spread
    bias = (-1.0 if reward == "oracle" else -2.0) if antmaze else 0.0
    # How well relabeled returns rank the true ones. Returns grow with length (alive bonuses), so
    # the rank correlation of per-step means shows whether a labeler ranks beyond length.
    stats.update(
        labeling_seconds=seconds,
        spearman=_spearman(returns, true_returns),
        spearman_per_step=_spearman(returns / lengths, true_returns / lengths),
        scale=scale,
        bias=bias,
        constant_returns=bool(spread <= 0 and not (reward == "oracle" and antmaze)),
        relabeled_returns=returns,
        true_returns=true_returns,
    )
    if verbose:
        _print_report(stats, reward, metric, info, lengths)
    return (r * scale + bias).astype(np.float32), stats
