"""Where the time of a drqv2.py run goes, per observation mode (a benchmark, not a test).

Measures, on one thread: MetaWorld simulation (env steps/s, random actions), rendering of 84x84
frames, labeling one finished episode against 2 demos (each reward), one DrQ-v2 update (state and
pixels, fp32 and bf16 autocast), and the GEMM-only time of a state-mode update at the same shapes;
then the env steps/s of a whole run in steady state (one update per 2 agent steps = 4 env steps)
and the largest budget that fits in 2 hours on one core. First, --preset paper (hidden 1024)
against --preset cpu (hidden 256), alone and with the other core busy (--widths: only that).

Example: OMP_NUM_THREADS=1 python benchmarks/drqv2_speed.py --task button-press-topdown-v3
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bookkeeping as bk  # noqa: E402
import drqv2  # noqa: E402
import online_data  # noqa: E402
import otirl_min  # noqa: E402


def per_call(fn, n: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def env_rates(task: str) -> tuple[float, float]:
    """(sim agent steps/s, sim + render agent steps/s)."""
    rates = []
    for pixels in (False, True):
        env = online_data.MetaWorld(task, pixels)
        env.reset(0)
        rng = np.random.default_rng(0)

        def step(env=env, rng=rng):
            if env.step(rng.uniform(-1, 1, 4))[3]:
                env.reset(1)

        rates.append(1.0 / per_call(step, 200))
        env.close()
    return rates[0], rates[1]


def update_ms(obs: str, precision: str, updates: int, preset: str = "paper") -> float:
    args = drqv2.resolve(drqv2.Args(obs=obs, preset=preset))
    shape = (9, 84, 84) if obs == "pixels" else (39,)
    agent = drqv2.make_agent(shape, 4, args)
    replay = drqv2.Replay(args.buffer_size, 63, shape, 4, obs == "pixels")
    rng = np.random.default_rng(0)
    for _ in range(4):
        frames = rng.integers(0, 255, (64, 3, 84, 84), dtype=np.uint8) if obs == "pixels" else None
        states = rng.normal(size=(64, 39)).astype(np.float32)
        replay.add(
            frames if obs == "pixels" else states, rng.uniform(-1, 1, (63, 4)), rng.normal(size=63)
        )

    def one():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            drqv2.update(agent, replay.sample(rng, args.batch_size, 3, args.gamma), args)

    return 1e3 * per_call(one, updates)


def gemm_ms(batch: int = 512, hidden: int = 1024, feat: int = 50, act: int = 4) -> float:
    """The matmuls of one state-mode update (critic fwd+bwd, target fwd, actor fwd+bwd, the
    critic's forward and input-gradient for the actor loss), each one torch.mm."""
    q = [(batch, feat + act, hidden), (batch, hidden, hidden), (batch, hidden, 1)]
    fwd_bwd = lambda layers: [s for m, k, n in layers for s in ((m, k, n), (k, m, n), (m, n, k))]  # noqa: E731
    pi = [(batch, feat, hidden), (batch, hidden, hidden), (batch, hidden, act)]
    shapes = 2 * fwd_bwd(q) + 2 * q + 2 * q + fwd_bwd(pi) + pi + 2 * [(m, n, k) for m, k, n in q]
    mats = [(torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)) for m, k, n in shapes]

    def run():
        for x, w, out in mats:
            torch.mm(x, w, out=out)

    return 1e3 * per_call(run, 10)


@contextlib.contextmanager
def other_core_busy(busy: bool):
    """A one-thread GEMM loop in another process while the block runs (a second training job)."""
    if not busy:
        yield
        return
    loop = "import torch; torch.set_num_threads(1); a = torch.randn(512, 512)\nwhile True: a @ a"
    proc = subprocess.Popen([sys.executable, "-c", loop])
    time.sleep(2)  # its imports done
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def widths(sim: float, updates: int) -> None:
    """--preset paper (hidden 1024) against --preset cpu (hidden 256), state mode, fp32: the
    update, its GEMM bound and a run's steady env steps/s, alone and with the other core busy."""
    for busy in (False, True):
        with other_core_busy(busy):
            for preset in ("paper", "cpu"):
                hidden = drqv2.HIDDEN[preset]
                ms, bound = update_ms("state", "fp32", updates, preset), gemm_ms(hidden=hidden)
                steady = 1.0 / (1.0 / (2 * sim) + ms / 1e3 / 4)
                other = "busy" if busy else "idle"
                print(f"--preset {preset:5} (hidden {hidden:4}), other core {other}: update "
                      f"{ms:6.1f} ms (GEMM bound {bound:5.1f}), ~{steady:.0f} env steps/s, "
                      f"1M env steps ~{1e6 / steady / 3600:.1f} h")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="button-press-topdown-v3")
    p.add_argument("--updates", type=int, default=10)
    p.add_argument("--widths", action="store_true", help="only --preset paper against cpu")
    args = p.parse_args()
    print(bk.machine_line())
    torch.set_num_threads(1)
    sim, render = env_rates(args.task)
    print(f"env: {sim:.0f} agent steps/s ({2 * sim:.0f} env steps/s), {render:.0f} with frames")
    widths(sim, args.updates)
    if args.widths:
        return
    demos = online_data.load_demos(args.task, 2, 0, "/tmp/otirl-demos", frames=False)
    feats = [online_data.state_features(d["states"]) for d in demos]
    episode = online_data.state_features(np.random.default_rng(0).normal(size=(63, 39)))
    for reward in otirl_min.ONLINE_REWARDS:
        ms = 1e3 * per_call(lambda r=reward: otirl_min.online_episode_rewards(episode, feats, r), 5)
        print(f"label one episode, {reward:>10}: {ms:7.2f} ms")
    bound = gemm_ms()
    print(f"GEMM-only state-mode update: {bound:.1f} ms")
    for obs in ("state", "pixels"):
        for precision in ("fp32", "bf16"):
            n = args.updates if obs == "state" else max(2, args.updates // 5)
            ms = update_ms(obs, precision, n)
            rate = sim if obs == "state" else render  # agent steps/s = 2 env steps each
            steady = 1.0 / (1.0 / (2 * rate) + ms / 1e3 / 4)  # one update per 4 env steps
            budget = 7200 * steady
            print(
                f"update {obs:>6} {precision}: {ms:8.1f} ms (/{bound:.0f} GEMM bound: "
                f"{ms / bound:.2f}x); run in steady state ~{steady:.0f} env steps/s, "
                f"2 h on one core ~{budget / 1e3:.0f}k env steps"
            )


if __name__ == "__main__":
    main()
