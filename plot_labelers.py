"""What each labeler matches: one trajectory against its expert (the figure of docs/labelers.md).

    python plot_labelers.py                       # hopper-medium-replay-local, the default episode
    python plot_labelers.py --episode 1104        # the expert against itself: every match diagonal

Column k of the figure is one labeler. Top row: its per-step rewards along the trajectory beside
the true reward, both z-scored along the trajectory (the rewards as `otirl_min.relabel` gives
them: squashed; its dataset-wide scale and bias drop out of the z-score), with the Pearson r and
Spearman rho of the two in the legend. Bottom row: what the labeler matched, over (agent step t,
expert step j): OT's and TemporalOT's transport plans mu*, Seg-match's segments Gamma_t and the
expert state picked inside each, Min-Dist's nearest expert state. The agent-step axes are shared,
so a reward above and its match below sit in the same column of pixels.

The expert is the dataset's best-return trajectory, as `relabel` chooses it (K = 1). Every number
comes from otirl_min's own functions; this file only draws them (matplotlib, Agg backend).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import pearsonr, spearmanr

import offline_data
import otirl_min as om

LABELERS = om.REWARDS[1:]  # the IRL labelers
TITLES = {
    "ot": "OT (OTR)",
    "temporalOT": "TemporalOT",
    "segMatch": "Seg-match",
    "minDist": "Min-Dist",
}
COLORS = {
    "ot": "tab:blue",
    "temporalOT": "tab:purple",
    "segMatch": "tab:green",
    "minDist": "tab:red",
}
CAPTIONS = {  # one line under each bottom-row panel: what the heatmap shows
    "ot": r"plan $\mu^*$: where agent step $t$'s mass goes, any expert step $j$",
    "temporalOT": r"plan $\mu^*$ on the band $|j - tT_e/T| \leq k_m$, cost of 3-step contexts",
    "segMatch": r"segment $\Gamma_t$ (the first $T_e$ mod $T$ are one longer), nearest state in it",
    "minDist": "the nearest expert state, anywhere in the expert",
}
FOOTNOTE = (
    r"Read down a column: above, the reward at agent step $t$; below, the expert steps $j$ that "
    r"step $t$ was compared with. OT and Min-Dist may match any expert step that looks alike;"
    "\n"
    r"TemporalOT only those within $k_m$ of the time-aligned $j = tT_e/T$; Seg-match only its "
    r"segment $\Gamma_t$, which runs ahead of $tT_e/T$ while the longer segments last."
)


class UsageError(Exception):
    """A bad command line: printed as one line, exit code 2."""


@dataclass
class Example:
    """One trajectory tau, its expert tau^e and where they come from."""

    env: str
    episode: int
    expert_index: int
    states: np.ndarray  # (T, S)
    expert: np.ndarray  # (T_e, S)
    true_rewards: np.ndarray  # (T,)
    true_return: float
    expert_return: float


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="hopper-medium-replay-local", help="a MuJoCo dataset id")
    p.add_argument("--dataset", default=None, help="any D4RL-format HDF5 file for --env")
    p.add_argument(
        "--episode",
        type=int,
        default=None,
        help="trajectory index, as relabel numbers them (default: the median-return trajectory "
        "among those at least a quarter of the expert's length)",
    )
    p.add_argument("--metric", default="cosine", choices=om.METRICS, help="cost c / Dist")
    p.add_argument("--out", default="results/figures/labelers_explained.png", help="PNG to write")
    return p.parse_args(argv)


# ----- the data: one trajectory and the expert -----
def default_episode(lengths: np.ndarray, returns: np.ndarray, expert_index: int) -> int:
    """The median-return trajectory among those at least T_e / 4 long (the expert excluded):
    a middling trajectory, long enough for its matches to be seen."""
    candidates = np.flatnonzero(lengths >= lengths[expert_index] // 4)
    candidates = candidates[candidates != expert_index]
    if candidates.size == 0:
        return expert_index
    by_return = candidates[np.argsort(returns[candidates], kind="stable")]
    return int(by_return[len(by_return) // 2])


def load_example(env: str, dataset_path: str | None, episode: int | None) -> Example:
    info = offline_data.dataset_info(env)
    if info.domain != "mujoco":
        raise UsageError(f"--env {env}: this figure is for MuJoCo datasets (got {info.domain})")
    data = offline_data.load_dataset(env, dataset_path)
    bounds = data["traj_bounds"]
    lengths = np.diff(bounds)
    returns = np.add.reduceat(data["rewards"].astype(np.float64), bounds[:-1])
    expert_index = int(om.select_experts(data, "mujoco", n_experts=1)[0])  # as relabel does
    if episode is None:
        episode = default_episode(lengths, returns, expert_index)
    if not 0 <= episode < len(lengths):
        raise UsageError(f"--episode {episode} is out of range: {env} has {len(lengths)} (0..)")
    trajectory = slice(bounds[episode], bounds[episode + 1])
    expert = slice(bounds[expert_index], bounds[expert_index + 1])
    return Example(
        env=env,
        episode=episode,
        expert_index=expert_index,
        states=data["observations"][trajectory].astype(np.float64),
        expert=data["observations"][expert].astype(np.float64),
        true_rewards=data["rewards"][trajectory].astype(np.float64),
        true_return=float(returns[episode]),
        expert_return=float(returns[expert_index]),
    )


# ----- the labelers: rewards and what they match, all from otirl_min -----
def relabel_rewards(ex: Example, metric: str) -> dict[str, np.ndarray]:
    """Each labeler's per-step rewards as relabel gives them, before its dataset-wide affine
    scale and bias: raw labeler rewards, then relabel's squashing (OT/TemporalOT 5 exp(5 T r / S),
    Seg-match/Min-Dist exp(r))."""
    T, S = ex.states.shape
    out = {}
    for name in LABELERS:
        raw = om.LABELERS[name](ex.states, ex.expert, metric)
        out[name] = om._squash_fn(name, T, S, antmaze=False)(raw)
    return out


def matches(ex: Example, metric: str) -> dict[str, dict]:
    """What each labeler matched: the two plans (with their costs), the segments and indices."""
    T, Te = len(ex.states), len(ex.expert)
    ot_plan, ot_cost = om.ot_plan(ex.states, ex.expert, metric)
    tot_plan, tot_cost = om.temporal_ot_plan(ex.states, ex.expert, metric)
    segments = om.segment_bounds(T, Te)
    cost = om.cost_matrix(ex.states, ex.expert, metric)  # Dist of Seg-match and Min-Dist
    return {
        "ot": {"plan": ot_plan, "cost": ot_cost},
        "temporalOT": {"plan": tot_plan, "cost": tot_cost, "band": om.band_mask(T, Te, 10)},
        "segMatch": {
            "cost": cost,
            "segments": segments,
            "index": om.matched_expert_index(ex.states, ex.expert, metric, bounds=segments),
        },
        "minDist": {"cost": cost, "index": om.matched_expert_index(ex.states, ex.expert, metric)},
    }


def zscore(x: np.ndarray) -> np.ndarray:
    """(x - mean) / std; a reward that is constant up to rounding (the expert against itself)
    stays a flat 0 instead of its rounding noise blown up to unit variance."""
    centred = x - x.mean()
    std = centred.std()
    return centred / std if std > 1e-9 * max(1.0, np.abs(x).max()) else np.zeros_like(x)


def correlations(r: np.ndarray, true_r: np.ndarray) -> tuple[float, float]:
    """(Pearson r, Spearman rho) of a labeler's per-step rewards with the true reward (NaN for a
    constant reward)."""
    if not zscore(r).any() or not zscore(true_r).any():
        return float("nan"), float("nan")
    return float(pearsonr(r, true_r).statistic), float(spearmanr(r, true_r).statistic)


def signed(x: float) -> str:
    """x to 2 decimals with a true minus sign, and no "-0.00"."""
    text = f"{x:.2f}"
    return "0.00" if text == "-0.00" else text.replace("-", "−")


# ----- drawing: x is always the agent step t, so each column lines up with its reward panel -----
def caption(ax, title: str, text: str) -> None:
    ax.set_title(title, fontsize=10, fontweight="bold", pad=15)
    ax.text(0.5, 1.015, text, transform=ax.transAxes, ha="center", va="bottom", fontsize=7.5)


def draw_rewards(ax, name: str, r: np.ndarray, true_r: np.ndarray) -> None:
    t = np.arange(len(r))
    pearson, spearman = correlations(r, true_r)
    ax.plot(t, zscore(true_r), color="0.5", lw=1.0, label="true reward")
    label = f"{TITLES[name]}  (Pearson {signed(pearson)}, Spearman {signed(spearman)})"
    ax.plot(t, zscore(r), color=COLORS[name], lw=1.0, label=label)
    low, high = ax.get_ylim()
    ax.set_ylim(low, high + 0.3 * (high - low))  # room for the legend above the curves
    ax.legend(fontsize=7, loc="upper left", framealpha=0.9)
    caption(ax, f"{TITLES[name]}: per-step reward", "relabel's (squashed) reward and the true one")
    ax.set_ylabel("reward, z-scored along the trajectory", fontsize=8)


def draw_plan(ax, plan: np.ndarray, cmap: str):
    """T mu*_tj: row t of mu* sums to 1/T, so column t of the image is where step t's mass goes
    (a distribution over expert steps j); the square-root colour scale keeps the faint spread of
    the entropic plan visible."""
    import matplotlib.colors

    T, Te = plan.shape
    return ax.imshow(
        (plan * T).T,
        origin="lower",
        aspect="auto",
        cmap=cmap,
        norm=matplotlib.colors.PowerNorm(0.5, vmin=0.0, vmax=float((plan * T).max())),
        extent=(-0.5, T - 0.5, -0.5, Te - 0.5),
        interpolation="antialiased",
    )


def draw_band_edges(ax, band: np.ndarray) -> None:
    """TemporalOT's allowed pairs: the first and last allowed expert step of each agent step."""
    Te, t = band.shape[1], np.arange(len(band))
    low, high = band.argmax(axis=1), Te - 1 - band[:, ::-1].argmax(axis=1)
    ax.plot(t, low - 0.5, color="tab:orange", lw=0.8, ls="--", label="band edges ($k_m$ = 10)")
    ax.plot(t, high + 0.5, color="tab:orange", lw=0.8, ls="--")


def draw_cost(ax, cost: np.ndarray):
    """The cost c(s_t, s^e_j) as a grey background: dark = close to the expert state."""
    T, Te = cost.shape
    return ax.imshow(
        cost.T,
        origin="lower",
        aspect="auto",
        cmap="Greys_r",
        alpha=0.55,  # faded, so that the matched steps on top stand out
        vmin=0.0,
        vmax=float(np.quantile(cost, 0.99)),
        extent=(-0.5, T - 0.5, -0.5, Te - 0.5),
        interpolation="antialiased",
    )


def draw_index(ax, index: np.ndarray, color: str, segments: np.ndarray | None, size: float):
    t = np.arange(len(index))
    if segments is not None:  # Gamma_t = expert steps [start_t, end_t)
        low, high = segments[:, 0] - 0.5, segments[:, 1] - 0.5
        ax.fill_between(t, low, high, step="mid", color="gold", lw=0, label=r"segment $\Gamma_t$")
    ax.scatter(t, index, s=size, color=color, lw=0, label="matched expert step")


def draw_time_aligned(ax, T: int, Te: int) -> None:
    t = np.arange(T)
    ax.plot(t, t * Te / T, color="black", lw=0.7, ls=":", label=r"time-aligned $j = tT_e/T$")


def draw_content(ax, name: str, match: dict, size: float = 5.0):
    """The heatmap (and markers) of one labeler's matches; returns the image for a colour bar."""
    T, Te = match["cost"].shape
    if name in ("temporalOT", "segMatch"):
        draw_time_aligned(ax, T, Te)
    if name in ("ot", "temporalOT"):
        image = draw_plan(ax, match["plan"], "Blues" if name == "ot" else "Purples")
        if name == "temporalOT":
            draw_band_edges(ax, match["band"])
        return image
    image = draw_cost(ax, match["cost"])
    draw_index(ax, match["index"], COLORS[name], match.get("segments"), size)
    return image


def add_zoom(ax, name: str, match: dict, T: int, Te: int) -> None:
    """A zoom on 20 agent steps mid-trajectory, where the thin band / segments can be seen."""
    t0 = max(0, T // 2 - 10)
    t1 = min(T - 1, t0 + 20)
    if "segments" in match:  # from the start of Gamma_t0 to the end of Gamma_t1
        j0, j1 = match["segments"][t0, 0], match["segments"][t1, 1]
    else:  # from the band's lower edge at t0 to its upper edge at t1
        j0, j1 = match["band"][t0].argmax(), Te - 1 - match["band"][t1, ::-1].argmax()
    j0, j1 = j0 - 8, j1 + 8
    inset = ax.inset_axes((0.56, 0.04, 0.42, 0.42))
    draw_content(inset, name, match, size=6.0)
    inset.set_xlim(t0 - 0.5, t1 + 0.5)
    inset.set_ylim(max(-0.5, j0), min(Te - 0.5, j1))
    inset.tick_params(labelsize=6)
    inset.set_title("zoom", fontsize=7, pad=2)
    ax.indicate_inset_zoom(inset, edgecolor="black", alpha=0.8)


def draw_match(ax, name: str, match: dict, T: int, Te: int):
    image = draw_content(ax, name, match)
    ax.set_xlim(-0.5, T - 0.5)
    ax.set_ylim(-0.5, Te - 0.5)
    if name != "ot":  # OT's panel has no markers to explain
        ax.legend(fontsize=7, loc="upper left", framealpha=0.9, markerscale=2)
    if name in ("temporalOT", "segMatch"):
        add_zoom(ax, name, match, T, Te)
    caption(ax, f"{TITLES[name]}: what it matches", CAPTIONS[name])
    ax.set_xlabel("agent step t", fontsize=8)
    ax.set_ylabel("expert step j", fontsize=8)
    return image


def make_figure(ex: Example, rewards: dict, matched: dict, metric: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T, Te = len(ex.states), len(ex.expert)
    fig, axes = plt.subplots(
        2, 4, figsize=(19, 9), sharex="col", gridspec_kw={"height_ratios": [1, 1.3]}
    )
    for k, name in enumerate(LABELERS):
        draw_rewards(axes[0, k], name, rewards[name], ex.true_rewards)
        image = draw_match(axes[1, k], name, matched[name], T, Te)
        bar = fig.colorbar(image, ax=axes[:, k], fraction=0.04, pad=0.07, location="bottom")
        plan = name in ("ot", "temporalOT")
        label = r"$T\,\mu^*_{tj}$ (share of step $t$'s mass)" if plan else r"cost $c(s_t, s^e_j)$"
        bar.set_label(label, fontsize=7)
        bar.ax.tick_params(labelsize=6)
    for ax in axes.flat:
        ax.tick_params(labelsize=7)
    fig.suptitle(
        f"{ex.env}: trajectory #{ex.episode} ($T$ = {T} steps, true return {ex.true_return:.0f}) "
        f"against the expert, trajectory #{ex.expert_index} ($T_e$ = {Te}, return "
        f"{ex.expert_return:.0f}, the best in the dataset); {metric} cost",
        fontsize=11,
    )
    fig.text(0.5, 0.03, FOOTNOTE, ha="center", va="bottom", fontsize=8.5)
    return fig, plt


def save(fig, plt, path: Path) -> None:
    """Same bytes on every rerun: no software/date metadata, written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=100, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    try:
        ex = load_example(args.env, args.dataset, args.episode)
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e)) from e
    rewards = relabel_rewards(ex, args.metric)
    matched = matches(ex, args.metric)
    fig, plt = make_figure(ex, rewards, matched, args.metric)
    out = Path(args.out)
    save(fig, plt, out)
    for name in LABELERS:
        pearson, spearman = correlations(rewards[name], ex.true_rewards)
        print(f"{TITLES[name]:>11}: Pearson r = {pearson:.3f}, Spearman rho = {spearman:.3f}")
    print(out)
    return out


if __name__ == "__main__":
    try:
        main()
    except UsageError as e:
        print(f"plot_labelers.py: error: {e}", file=sys.stderr)
        sys.exit(2)
