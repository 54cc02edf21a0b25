"""Tests of iql.py: loss functions on hand-computed values, presets, the schedule, end-to-end
smoke runs on a tiny D4RL-format file evaluated in Hopper-v5 (every reward; segMatch through
the command line in a subprocess), determinism across processes, exact resume after a kill,
and clear errors for bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import bookkeeping as bk
import iql
import offline_data
from tests.d4rl_fixtures import write_tiny_d4rl

ROOT = Path(__file__).resolve().parents[1]
ENV = "hopper-medium-v2"  # hopper dims (obs 11, act 3): evaluation runs in Hopper-v5
# Tiny networks and batches keep a smoke run at ~2 s (mostly imports); the defaults are tested
# by the unit tests and benchmarks/iql_update.py.
SMALL = ["--hidden-dims", "32", "32", "--batch-size", "32", "--eval-episodes", "1",
         "--eval-max-steps", "20", "--log-every", "50"]  # fmt: skip


# ----- losses -----
def test_expectile_loss_is_asymmetric():
    # weight τ where Q - V > 0, 1 - τ otherwise (OTR's jnp.where(diff > 0, τ, 1 - τ))
    assert iql.expectile_loss(torch.tensor([1.0]), 0.9).item() == pytest.approx(0.9)
    assert iql.expectile_loss(torch.tensor([-1.0]), 0.9).item() == pytest.approx(0.1)
    assert iql.expectile_loss(torch.tensor([2.0, -2.0]), 0.7).item() == pytest.approx(2.0)
    assert iql.expectile_loss(torch.tensor([0.0]), 0.7).item() == 0.0
    # τ = 0.5 is half the MSE
    d = torch.tensor([0.3, -1.2, 2.0])
    assert iql.expectile_loss(d, 0.5).item() == pytest.approx(0.5 * d.square().mean().item())


def test_awr_weights_are_clipped_at_100():
    w = iql.awr_weights(torch.tensor([0.0, 1.0, -1.0, 10.0]), 3.0)
    expected = [1.0, math.exp(3.0), math.exp(-3.0), 100.0]
    assert w.tolist() == pytest.approx(expected, rel=1e-6)


def test_td_target_masks_terminals():
    y = iql.td_target(torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.0]), torch.tensor([2.0, 2.0]),
                      0.99)  # fmt: skip
    assert y.tolist() == pytest.approx([1.0 + 0.99 * 2.0, 1.0])


def test_gaussian_log_prob_and_losses():
    a, mean, log_std = torch.randn(5, 3), torch.randn(5, 3), torch.randn(3)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(a).sum(-1)
    torch.testing.assert_close(iql.gaussian_log_prob(a, mean, log_std), ref)
    assert iql.actor_loss(torch.tensor([1.0, 2.0]), torch.tensor([-1.0, -3.0])).item() == 3.5
    q, target = torch.tensor([[1.0, 2.0], [3.0, 4.0]]), torch.tensor([1.0, 1.0])
    assert iql.critic_loss(q, target).item() == pytest.approx(0.5 + 6.5)  # sum of the two MSEs


# ----- networks, presets, schedule -----
def test_presets_and_overrides():
    mujoco = iql.resolve(iql.Args(env="hopper-medium-replay-v2"))
    assert (mujoco.temperature, mujoco.expectile, mujoco.normalize_states) == (3.0, 0.7, True)
    assert (mujoco.eval_every, mujoco.eval_episodes, mujoco.actor_dropout) == (10_000, 10, 0.0)
    adroit = iql.resolve(iql.Args(env="pen-human-v1"))
    assert (adroit.temperature, adroit.expectile, adroit.normalize_states) == (0.5, 0.7, True)
    ant = iql.resolve(iql.Args(env="antmaze-umaze-v2"))
    assert (ant.temperature, ant.expectile, ant.normalize_states) == (10.0, 0.9, False)
    assert (ant.eval_every, ant.eval_episodes) == (50_000, 100)
    mine = iql.resolve(iql.Args(env="antmaze-umaze-v2", temperature=1.0, normalize_states=True))
    assert (mine.temperature, mine.normalize_states, mine.expectile) == (1.0, True, 0.9)


def test_cosine_decay_on_the_policy_only():
    args = iql.resolve(iql.Args(steps=10, hidden_dims=(8, 8)))
    agent = iql.make_agent(11, 3, args)
    lrs = []
    for _ in range(10):
        lrs.append([opt.param_groups[0]["lr"] for opt in (agent.actor_opt, agent.q_opt)])
        agent.scheduler.step()
    assert lrs[0] == pytest.approx([3e-4, 3e-4])
    assert lrs[5] == pytest.approx([1.5e-4, 3e-4])
    assert [agent.actor_opt.param_groups[0]["lr"], agent.q_opt.param_groups[0]["lr"]] == (
        pytest.approx([0.0, 3e-4])
    )


def test_update_equals_sequential_otr_steps():
    """The update (one backward for actor + Q, then their Adam steps) equals OTR's plain sequence:
    V step, actor step with the new V, Q step onto r + γ·mask·V_new(s'), Polyak."""
    args = iql.resolve(iql.Args(steps=4, hidden_dims=(16, 16), temperature=3.0))
    ours, ref = iql.make_agent(11, 3, args), iql.make_agent(11, 3, args)  # both seed 0
    opt = {k: torch.optim.Adam(m.parameters(), lr=3e-4, foreach=False)
           for k, m in (("v", ref.vf), ("pi", ref.actor), ("q", ref.qf))}  # fmt: skip
    batches = torch.randn(4, 64, 2 * 11 + 3 + 2)  # (steps, batch, row)
    batches[..., 11 + 3 + 1] = (batches[..., 11 + 3 + 1] > -1).float()  # mask in {0, 1}
    for t, batch in enumerate(batches):
        iql.update(ours, batch, args)
        obs, act, rew, mask, nxt = offline_data.split_batch(batch, 11, 3)
        q = ref.q_target(obs, act).min(0).values.detach()
        iql.optimizer_step(opt["v"], iql.expectile_loss(q - ref.vf(obs).squeeze(-1), 0.7).sum())
        w = iql.awr_weights(q - ref.vf(obs).squeeze(-1).detach(), 3.0)
        opt["pi"].param_groups[0]["lr"] = 3e-4 * 0.5 * (1 + math.cos(math.pi * t / 4))
        log_prob = iql.gaussian_log_prob(act, *ref.actor(obs))
        iql.optimizer_step(opt["pi"], iql.actor_loss(w, log_prob).sum())
        y = iql.td_target(rew, mask, ref.vf(nxt).squeeze(-1).detach(), 0.99)
        iql.optimizer_step(opt["q"], iql.critic_loss(ref.qf(obs, act), y).sum())
        for p_t, p in zip(ref.q_target.parameters(), ref.qf.parameters(), strict=True):
            p_t.data.mul_(1 - 5e-3).add_(5e-3 * p.data)
    for name in ("vf", "actor", "qf", "q_target"):
        for (k, a), b in zip(getattr(ours, name).state_dict().items(),
                             getattr(ref, name).state_dict().values(), strict=True):  # fmt: skip
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=f"{name}.{k}")


# ----- end to end -----
@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "tiny-hopper.hdf5"
    write_tiny_d4rl(path, obs_dim=11, act_dim=3)
    return path


def cli(tiny: Path, out: Path, *extra: str) -> list[str]:
    base = [sys.executable, str(ROOT / "iql.py"), "--env", ENV, "--dataset", str(tiny)]
    return base + ["--out", str(out), *SMALL, *extra]


def run_dir(out: Path, reward: str, seed: int = 0) -> Path:
    return out / f"{ENV}__iql__{reward}__{seed}"


def check_summary(d: Path, reward: str, steps: int, every: int) -> dict:
    summary = json.loads((d / "summary.json").read_text())
    assert summary["steps"] == steps and summary["reward"] == reward
    assert [s["step"] for s in summary["normalized_scores"]] == list(range(every, steps + 1, every))
    assert all(math.isfinite(s["normalized_score"]) for s in summary["normalized_scores"])
    assert math.isfinite(summary["normalized_score_avg4"])
    assert summary["labeling_seconds"] >= 0 and summary["updates_per_second"] > 0
    assert (d / "checkpoint.pt").exists() and list(d.glob("events.out.tfevents.*"))
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["oracle", "ot", "temporalOT", "minDist"])
def test_smoke_run_in_process(tiny, tmp_path, reward):
    """main() end to end; segMatch runs through the command line in the resume test below."""
    args = iql.Args(env=ENV, dataset=str(tiny), out=str(tmp_path), reward=reward, steps=200,
                    eval_every=100, eval_episodes=1, eval_max_steps=20, log_every=50,
                    hidden_dims=(32, 32), batch_size=32)  # fmt: skip
    result = iql.main(args)
    summary = check_summary(run_dir(tmp_path, reward), reward, 200, 100)
    assert result["normalized_scores"] == summary["normalized_scores"]


def assert_same_state(c1: dict, c2: dict) -> None:
    for name in ("vf", "actor", "qf", "q_target"):
        for k, v in c1[name].items():
            assert torch.equal(v, c2[name][k]), f"{name}.{k}"
    for name in ("v_opt", "actor_opt", "q_opt"):
        for i, st in c1[name]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, c2[name]["state"][i][k]), f"{name}.{i}.{k}"
    assert c1["scheduler"]["last_epoch"] == c2["scheduler"]["last_epoch"]


@pytest.mark.slow
def test_cli_smoke_and_resume_after_kill(tiny, tmp_path):
    """Command-line smoke run (segMatch) = the uninterrupted reference; a second run of the same
    seed is SIGKILLed after its first checkpoint and resumed: both must end bitwise equal."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # dropout on, so the resumed run must also restore the torch RNG
    args = ["--reward", "segMatch", "--steps", "300", "--eval-every", "100"]
    args += ["--actor-dropout", "0.1"]
    full = subprocess.Popen(cli(tiny, tmp_path / "full", *args), env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    ckpt = run_dir(tmp_path / "cut", "segMatch") / "checkpoint.pt"
    proc = subprocess.Popen(cli(tiny, tmp_path / "cut", *args), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    while not ckpt.exists() and proc.poll() is None:
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cut = torch.load(ckpt, weights_only=True)["progress"]["step"]
    assert cut < 300, "the run finished before it could be killed"
    resumed = subprocess.run(cli(tiny, tmp_path / "cut", *args, "--resume"), env=env,
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    _, err = full.communicate(timeout=120)
    assert full.returncode == 0, err
    s_full = check_summary(run_dir(tmp_path / "full", "segMatch"), "segMatch", 300, 100)
    s_cut = check_summary(run_dir(tmp_path / "cut", "segMatch"), "segMatch", 300, 100)
    # two processes, same seed: same first losses (the cut run's come from its first process)
    # and, via the checkpoints below, the same relabeled rewards
    assert s_cut["first_losses"] == s_full["first_losses"]
    assert s_cut["normalized_scores"] == s_full["normalized_scores"]
    assert s_cut["normalized_score_avg4"] == s_full["normalized_score_avg4"]
    c_full, c_cut = (torch.load(run_dir(tmp_path / n, "segMatch") / "checkpoint.pt",
                                weights_only=True) for n in ("full", "cut"))  # fmt: skip
    assert torch.equal(c_full["rewards"], c_cut["rewards"])
    assert_same_state(c_full, c_cut)
    assert torch.equal(c_full["rng"]["sampler"], c_cut["rng"]["sampler"])


@pytest.mark.slow
def test_ctrl_c_is_one_line_naming_the_checkpoint_and_the_resume_command(tiny, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = ["--steps", "100000", "--eval-every", "20"]
    ckpt = run_dir(tmp_path, "oracle") / "checkpoint.pt"
    # SIGINT's default disposition, as a terminal gives it: a pytest started in the background
    # (`cmd &` in a script) ignores SIGINT, and Python then installs no KeyboardInterrupt.
    default_sigint = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cli(tiny, tmp_path, *args), env=env, text=True,
                            preexec_fn=default_sigint, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    while not ckpt.exists() and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.startswith("iql.py:")]
    assert proc.returncode == 130 and "Traceback" not in err and len(lines) == 1, err
    assert (
        "interrupted; last checkpoint in" in lines[0]
        and str(run_dir(tmp_path, "oracle")) in lines[0]
    )
    assert lines[0].endswith("--resume") and "iql.py --env" in lines[0]


# ----- errors -----
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env", "hopper-nonsense-v9"], "unknown dataset id"),
        (["--dataset", "/nonexistent/x.hdf5"], "no such file"),
        (["--reward", "maxEnt"], "maxEnt"),
    ],
)
def test_clear_errors(flags, message, monkeypatch, capsys):
    """The command line prints a one-line error (no traceback) and exits non-zero."""
    monkeypatch.setattr(sys, "argv", ["iql.py", "--env", ENV, "--reward", "oracle", *flags])
    with pytest.raises(SystemExit) as exit_info:
        iql.cli()
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_unknown_reward_in_python_api():
    with pytest.raises(bk.UsageError, match="unknown reward"):
        iql.resolve(iql.Args(reward="maxEnt"))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--steps", "-5"], "--steps must be >= 1"),
        (["--batch-size", "-4"], "--batch-size must be >= 1"),
        (["--batch-size", "0"], "--batch-size must be >= 1"),
        (["--eval-every", "0"], "--eval-every must be >= 1"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1"),
        (["--expectile", "1.5"], "--expectile must be in (0, 1), got 1.5"),
        (["--gamma", "2"], "--gamma must be in [0, 1)"),
        (["--tau", "nan"], "--tau must be in (0, 1]"),
        (["--actor-lr", "0"], "--actor-lr must be > 0"),
        (["--hidden-dims", "0", "4"], "--hidden-dims must be"),
    ],
)
def test_numeric_flags_are_checked(flags, message, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["iql.py", "--env", ENV, *flags])
    with pytest.raises(SystemExit) as exit_info:
        iql.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_resume_refuses_a_truncated_checkpoint_and_other_data(tiny, tmp_path, capsys):
    args = iql.Args(env=ENV, dataset=str(tiny), out=str(tmp_path), steps=40, eval_every=20,
                    eval_episodes=1, eval_max_steps=5, hidden_dims=(8,), batch_size=8)  # fmt: skip
    iql.main(args)
    ckpt = run_dir(tmp_path, "oracle") / "checkpoint.pt"
    other = tmp_path / "other.hdf5"  # same size, one reward changed
    write_tiny_d4rl(other, obs_dim=11, act_dim=3)
    import h5py

    with h5py.File(other, "r+") as f:
        f["rewards"][3] = f["rewards"][3] + 1.0
    resume = dataclasses.replace(args, resume=True)
    with pytest.raises(bk.UsageError, match="dataset differs"):
        iql.main(dataclasses.replace(resume, dataset=str(other)))
    ckpt.write_bytes(ckpt.read_bytes()[:1000])  # a run killed while the disk was full
    with pytest.raises(bk.UsageError, match="not a readable checkpoint"):
        iql.main(resume)


def test_polyak_update_moves_targets_by_tau():
    torch.manual_seed(0)
    online, target = iql.TwinQ(3, 1, (4,)), iql.TwinQ(3, 1, (4,)).requires_grad_(False)
    before = [p.clone() for p in target.parameters()]
    iql.polyak_update(target, online, 0.25)
    for b, t, p in zip(before, target.parameters(), online.parameters(), strict=True):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * p.detach())


# ----- the numbers and the run folder's rules (issue 21: the bookkeeping moved, no number moved)
def tiny_args(tiny: Path, out: Path, learner=iql, **kw) -> iql.Args:
    base = dict(env=ENV, dataset=str(tiny), out=str(out), steps=40, eval_every=20, eval_episodes=1,
                eval_max_steps=20, hidden_dims=(32, 32), batch_size=32, log_every=20)  # fmt: skip
    return learner.Args(**{**base, **kw})


def test_run_records_hold_no_machine_path(tiny, tmp_path, monkeypatch):
    """Paths below the working directory are recorded relative to it, absolute as given or not."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "tiny.hdf5").write_bytes(tiny.read_bytes())
    iql.main(tiny_args(Path("data/tiny.hdf5"), tmp_path / "r", steps=20, eval_every=20))
    folder = run_dir(tmp_path / "r", "oracle")
    ckpt = torch.load(folder / "checkpoint.pt", weights_only=True)
    for text in ((folder / "summary.json").read_text(), json.dumps(ckpt["config"])):
        assert str(tmp_path) not in text
        assert '"out": "r"' in text and '"dataset": "data/tiny.hdf5"' in text
    resumed = iql.main(tiny_args(tmp_path / "data/tiny.hdf5", Path("r"), steps=20, eval_every=20,
                                 resume=True))  # fmt: skip
    assert resumed["config"]["dataset"] == "data/tiny.hdf5"  # the same file, named either way


def listing(folder: Path) -> dict:
    """Each file of a folder: its modification time and content."""
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.iterdir()}


def test_resume_of_a_finished_run_reads_it_and_writes_nothing(tiny, tmp_path):
    first = iql.main(tiny_args(tiny, tmp_path, steps=20, eval_every=20))
    folder = run_dir(tmp_path, "oracle")
    before = listing(folder)
    again = iql.main(tiny_args(tiny, tmp_path, steps=20, eval_every=20, resume=True))
    assert again["wall_seconds"] == first["wall_seconds"] and again["steps"] == 20
    assert listing(folder) == before  # no file added or touched: no new TensorBoard events file


def test_resume_of_a_folder_with_only_a_stacked_previous_checkpoint_is_refused(tiny, tmp_path):
    """A stacked run killed between its seeds' saves can leave a seed's folder with only
    checkpoint.prev.pt: plain iql.py must not start afresh over it, but name iql_stacked.py."""
    args = tiny_args(tiny, tmp_path, steps=20, eval_every=20)
    iql.main(args)
    folder = run_dir(tmp_path, "oracle")
    (folder / "checkpoint.pt").rename(folder / bk.PREVIOUS)
    (folder / "summary.json").unlink()
    before = listing(folder)
    with pytest.raises(bk.UsageError, match=r"only checkpoint\.prev\.pt.*iql_stacked\.py"):
        iql.main(dataclasses.replace(args, resume=True))
    assert listing(folder) == before


def test_resume_refuses_a_corrupt_but_readable_checkpoint(tiny, tmp_path):
    """64 bytes zeroed inside checkpoint.pt: torch.load reads it, its content hash refuses it."""
    args = tiny_args(tiny, tmp_path, steps=20, eval_every=20)
    iql.main(args)
    ckpt = run_dir(tmp_path, "oracle") / "checkpoint.pt"
    data = bytearray(ckpt.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    ckpt.write_bytes(bytes(data))
    torch.load(ckpt, weights_only=True)  # readable
    with pytest.raises(bk.UsageError, match=r"not a readable checkpoint \(corrupt"):
        iql.main(dataclasses.replace(args, resume=True))


def test_a_run_folder_holds_one_configuration(tiny, tmp_path):
    iql.main(tiny_args(tiny, tmp_path, steps=20))
    with pytest.raises(bk.UsageError, match="already holds a run.*--resume.*--out.*--overwrite"):
        iql.main(tiny_args(tiny, tmp_path, steps=20, gamma=0.5))
    again = iql.main(tiny_args(tiny, tmp_path, steps=20, gamma=0.5, overwrite=True))
    assert again["config"]["gamma"] == 0.5
    assert len(list(run_dir(tmp_path, "oracle").glob("events.out.tfevents.*"))) == 1


@pytest.mark.slow
def test_one_process_per_run_folder(tiny, tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import bookkeeping as bk, sys, time; from pathlib import Path; "
         "from types import SimpleNamespace as A; "
         f"bk.claim_run_dir(Path({str(run_dir(tmp_path, 'oracle'))!r}), A(resume=False)); "
         "print('locked', flush=True); time.sleep(60)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(bk.UsageError, match="in use by another process"):
            iql.main(tiny_args(tiny, tmp_path))
    finally:
        holder.kill()
        holder.wait()


def test_a_diverging_run_stops_with_one_line(tiny, tmp_path, monkeypatch, capsys):
    flags = ["--env", ENV, "--dataset", str(tiny), "--out", str(tmp_path), "--critic-lr", "1e30",
             *SMALL[:5], "--steps", "40", "--eval-every", "20", "--log-every", "10",
             "--eval-episodes", "1", "--eval-max-steps", "5"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["iql.py", *flags])
    with pytest.raises(SystemExit) as exit_info:
        iql.cli()
    err = capsys.readouterr().err.replace("\r", "\n").splitlines()  # tqdm's bar ends in \r
    assert exit_info.value.code == 1 and "Traceback" not in "\n".join(err)
    assert any(line.startswith("iql.py: error: step ") and "not finite" in line for line in err)
    summary = run_dir(tmp_path, "oracle") / "summary.json"
    assert not summary.exists() or "NaN" not in summary.read_text()


@pytest.mark.parametrize(
    "flags, message",
    [(["--device", "tpu"], "--device tpu is not usable"),
     (["--device", "nonsense"], "--device nonsense is not usable")],
)  # fmt: skip
def test_unusable_devices(flags, message, tmp_path, monkeypatch, capsys):
    argv = ["iql.py", "--env", ENV, "--dataset", "/nonexistent.hdf5", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", [*argv, *flags])
    with pytest.raises(SystemExit) as exit_info:
        iql.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_track_mirrors_the_run_to_wandb_offline(tiny, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    iql.main(tiny_args(tiny, tmp_path, steps=20, track=True))
    assert list((run_dir(tmp_path, "oracle") / "wandb").glob("offline-run-*/*.wandb"))


@pytest.mark.parametrize(
    "learner, flags",
    [("iql", ["--seed", "-1"]), ("iql_stacked", ["--seeds", "-1"]),
     ("iql", ["--seed", "4294967296"]), ("iql_stacked", ["--seeds", "0", "4294967296"]),
     ("rebrac", ["--seed", "-5"]),
     ("drqv2", ["--seed", "4294967296"]), ("drqv2", ["--demo-seed", "-1"])],
)  # fmt: skip
def test_a_seed_out_of_range_is_one_line_and_creates_nothing(learner, flags, tmp_path, monkeypatch,
                                                             capsys):  # fmt: skip
    module = __import__(learner)
    target = ["--task", "button-press-topdown-v3"] if learner == "drqv2" else ["--env", ENV]
    monkeypatch.setattr(
        sys, "argv", [f"{learner}.py", *target, "--out", str(tmp_path / "r"), *flags]
    )
    with pytest.raises(SystemExit) as exit_info:
        module.cli()
    err = capsys.readouterr().err
    assert (
        exit_info.value.code == 2 and "in [0, 2**32)" in err and len(err.strip().splitlines()) == 1
    )
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("learner", ["iql", "iql_stacked", "rebrac", "drqv2"])
def test_a_bad_mujoco_gl_is_one_line(learner, tiny, tmp_path, monkeypatch, capsys):
    module = __import__(learner)
    target = ["--task", "button-press-topdown-v3"] if learner == "drqv2" else ["--env", ENV]
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    monkeypatch.setattr(sys, "argv", [f"{learner}.py", *target, "--out", str(tmp_path / "r")])
    with pytest.raises(SystemExit) as exit_info:
        module.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "MUJOCO_GL=bogus" in err and "egl or osmesa" in err
