"""Tests of rebrac.py: losses on hand-computed values, the update order, presets against the
paper's Tables 9-10 and CORL's configs, networks and init, smoke runs of ReBRAC default, tuned and
TD3+BC, exact resume after a kill, the tuning grid, and clear errors for bad flags."""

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
import rebrac
import rebrac_grid
import rebrac_presets as presets
from tests.d4rl_fixtures import write_tiny_d4rl

ROOT = Path(__file__).resolve().parents[1]
ENV = "hopper-medium-v2"  # hopper dims (obs 11, act 3): evaluation runs in Hopper-v5
SMALL = ["--hidden-dim", "32", "--batch-size", "32", "--eval-episodes", "1"]
SMALL += ["--eval-max-steps", "20", "--log-every", "50"]


def small_args(tiny: Path, out: Path, **kw) -> rebrac.Args:
    base = dict(env=ENV, dataset=str(tiny), out=str(out), hidden_dim=32, batch_size=32,
                eval_episodes=1, eval_max_steps=20, log_every=50)  # fmt: skip
    return rebrac.Args(**{**base, **kw})


def source_of(args: rebrac.Args) -> str:
    """summary.json's coefficients_source of a resolved run."""
    return presets.coefficients_source(args, offline_data.dataset_info(args.env))


def grid_args(tiny: Path, out: Path, **kw) -> rebrac_grid.GridArgs:
    return rebrac_grid.GridArgs(**dataclasses.asdict(small_args(tiny, out, **kw)))


# ----- losses -----
def test_bc_penalty_sums_over_action_dims():
    a, b = torch.tensor([[1.0, 2.0, -1.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    assert rebrac.bc_penalty(a, b).tolist() == [1.0 + 4.0 + 4.0]  # a sum, not a mean


def test_critic_target_subtracts_the_next_action_penalty():
    # y = r + γ mask (min Q' − β_c Σ (ã' − a'_data)²) = 1 + 0.9 (5 − 0.5·(0.25 + 1))
    r, mask, next_q = torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.0]), torch.tensor([5.0, 5.0])
    pi, data = torch.tensor([[0.5, 1.0], [0.5, 1.0]]), torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    y = rebrac.critic_target(r, mask, next_q, pi, data, gamma=0.9, critic_bc=0.5)
    assert y.tolist() == pytest.approx([1 + 0.9 * (5 - 0.5 * 1.25), 1.0])


def test_critic_loss_is_the_sum_of_the_two_mses():
    q, y = torch.tensor([[1.0, 2.0], [3.0, 4.0]]), torch.tensor([1.0, 1.0])
    assert rebrac.critic_loss(q, y).item() == pytest.approx(0.5 + 6.5)


def test_actor_loss_by_hand_with_detached_lambda():
    pi = torch.tensor([[0.5, -0.5], [0.0, 1.0]], requires_grad=True)
    act = torch.zeros(2, 2)
    q = torch.tensor([2.0, -4.0], requires_grad=True)
    loss = rebrac.actor_loss(pi, act, q, actor_bc=0.1)
    lam = 1 / 3.0  # 1 / mean|Q|
    expected = ((0.1 * 0.5 - lam * 2.0) + (0.1 * 1.0 + lam * 4.0)) / 2
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    assert q.grad.tolist() == pytest.approx([-lam / 2, -lam / 2])  # λ carries no gradient
    assert pi.grad.flatten().tolist() == pytest.approx(
        [0.05, -0.05, 0.0, 0.1]
    )  # d/dπ of β Σ(π-a)²/B


def test_actor_uses_the_min_over_critics_and_leaves_critic_grads_alone():
    args = rebrac.resolve(rebrac.Args(env=ENV, hidden_dim=8, actor_bc=0.0, critic_bc=0.0))
    torch.manual_seed(0)
    agent = rebrac.make_agent(11, 3, args)
    obs, act = torch.randn(16, 11), torch.randn(16, 3).clamp(-1, 1)
    pi = agent.actor(obs)
    q_min = agent.critic(obs, pi).min(0).values
    expected = rebrac.actor_loss(pi, act, q_min, 0.0)
    assert torch.equal(q_min, torch.minimum(*agent.critic(obs, pi)))
    before = [p.clone() for p in agent.critic.parameters()]
    loss = rebrac.actor_step(agent, obs, act, args)
    assert loss.item() == pytest.approx(expected.item())
    assert all(p.grad is None for p in agent.critic.parameters())
    for b, p in zip(before, agent.critic.parameters(), strict=True):
        assert torch.equal(b, p)  # the actor step never moves the critic


def test_update_order_critic_every_step_actor_and_targets_every_second():
    args = rebrac.resolve(rebrac.Args(env=ENV, hidden_dim=8))
    torch.manual_seed(0)
    agent = rebrac.make_agent(11, 3, args)
    batch = torch.randn(32, 2 * 11 + 2 * 3 + 2).clamp(-1, 1)
    snap = lambda m: [p.clone() for p in m.parameters()]  # noqa: E731
    moved = lambda old, m: any(not torch.equal(o, p) for o, p in zip(old, m.parameters()))  # noqa: E731, B905
    log = []
    for step in range(1, 5):
        nets = {n: snap(getattr(agent, n)) for n in rebrac.Agent.STATE[:4]}
        losses = rebrac.update(agent, batch, args, step)
        log.append({n: moved(old, getattr(agent, n)) for n, old in nets.items()})
        assert ("actor_loss" in losses) == (step % 2 == 1)
    assert [e["critic"] for e in log] == [True] * 4
    for name in ("actor", "critic_target"):
        assert [e[name] for e in log] == [True, False, True, False], name
    # the actor target moves toward the actor before its update, which at step 1 it still equals
    assert [e["actor_target"] for e in log] == [False, False, True, False]


def test_actor_target_moves_toward_the_actor_before_its_update():
    """CORL: incremental_update on the actor params *before* this step's actor update; the critic
    target toward the critic after this step's critic update. Both on actor steps only."""
    args = rebrac.resolve(rebrac.Args(env=ENV, hidden_dim=8))
    torch.manual_seed(0)
    agent = rebrac.make_agent(11, 3, args)
    batch = torch.randn(32, 2 * 11 + 2 * 3 + 2).clamp(-1, 1)
    params = lambda m: [p.detach().clone() for p in m.parameters()]  # noqa: E731
    lerp = lambda old, new: [o + args.tau * (n - o) for o, n in zip(old, new, strict=True)]  # noqa: E731
    for step in range(1, 6):
        actor, actor_t = params(agent.actor), params(agent.actor_target)
        critic_t = params(agent.critic_target)
        rebrac.update(agent, batch, args, step)
        if (step - 1) % args.policy_freq:
            continue
        want = lerp(actor_t, actor)  # the actor before its update
        for got, w in zip(agent.actor_target.parameters(), want, strict=True):
            torch.testing.assert_close(got, w, rtol=0, atol=1e-7)
        want = lerp(critic_t, params(agent.critic))  # the critic after its update
        for got, w in zip(agent.critic_target.parameters(), want, strict=True):
            torch.testing.assert_close(got, w, rtol=0, atol=1e-7)


# ----- networks -----
def test_networks_and_edac_init():
    torch.manual_seed(0)
    actor, critic = rebrac.Actor(11, 3, 64, 3), rebrac.TwinCritic(14, 64, 3, layer_norm=True)
    assert len(actor.layers) == 4
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in actor.modules())
    for layer in actor.layers[:-1]:
        assert torch.all(layer.bias == 0.1)
        assert layer.weight.abs().max() <= 1 / math.sqrt(layer.in_features)
    last = actor.layers[-1]
    assert last.weight.abs().max() <= 1e-3 and last.bias.abs().max() <= 1e-3
    assert actor(torch.randn(5, 11)).abs().max() < 1  # tanh
    for q in critic.qs:  # Linear -> ReLU -> LayerNorm (eps 1e-6), three times, then Linear(1)
        kinds = [type(m).__name__ for m in q]
        assert kinds == ["Linear", "ReLU", "LayerNorm"] * 3 + ["Linear"]
        assert all(m.eps == 1e-6 for m in q if isinstance(m, torch.nn.LayerNorm))
        assert torch.all(q[0].bias == 0.1) and q[-1].weight.abs().max() <= 3e-3
    w0, w1 = (q[0].weight for q in critic.qs)
    assert not torch.equal(w0, w1)  # two independent critics
    obs, act = torch.randn(7, 11), torch.randn(7, 3)
    expected = torch.stack([q(torch.cat([obs, act], -1)).squeeze(-1) for q in critic.qs])
    torch.testing.assert_close(critic(obs, act), expected)
    no_ln = rebrac.TwinCritic(14, 8, 2, layer_norm=False)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in no_ln.modules())


def test_bf16_autocast_keeps_float32_weights_and_losses():
    args = rebrac.resolve(rebrac.Args(env=ENV, hidden_dim=16, precision="bf16"))
    torch.manual_seed(0)
    agent = rebrac.make_agent(11, 3, args)
    batch = torch.randn(32, 2 * 11 + 2 * 3 + 2).clamp(-1, 1)
    losses = rebrac.update(agent, batch, args, 1)
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in losses.values())
    assert all(p.dtype == torch.float32 for p in agent.critic.parameters())
    torch.manual_seed(0)
    ref = rebrac.make_agent(11, 3, dataclasses.replace(args, precision="fp32"))
    ref_losses = rebrac.update(ref, batch, dataclasses.replace(args, precision="fp32"), 1)
    assert losses["critic_loss"].item() == pytest.approx(ref_losses["critic_loss"].item(), rel=0.05)


# ----- presets -----
def test_tuned_presets_are_the_papers_tables_9_and_10():
    r = rebrac.resolve(
        rebrac.Args(env="hopper-medium-replay-v2", reward="segMatch", preset="tuned")
    )
    assert (r.actor_bc, r.critic_bc, r.batch_size, r.actor_lr, r.gamma) == (
        0.1,
        0.001,
        256,
        1e-3,
        0.99,
    )
    r = rebrac.resolve(rebrac.Args(env="walker2d-medium-expert", reward="minDist", preset="tuned"))
    assert (r.actor_bc, r.critic_bc) == (0.01, 0.001)
    r = rebrac.resolve(rebrac.Args(env="antmaze-large-play-v2", reward="ot", preset="tuned"))
    assert (r.actor_bc, r.critic_bc, r.gamma, r.actor_lr, r.critic_lr) == (
        0.001,
        0,
        0.99,
        3e-4,
        3e-4,
    )
    r = rebrac.resolve(rebrac.Args(env="pen-cloned-v1", reward="segMatch", preset="tuned"))
    assert (r.actor_bc, r.critic_bc, r.batch_size) == (0.1, 0.1, 256)
    # no Table 9/10 entry: CORL's coefficients (TemporalOT on AntMaze, door, the oracle)
    r = rebrac.resolve(rebrac.Args(env="antmaze-umaze-v2", reward="temporalOT", preset="tuned"))
    assert (r.actor_bc, r.critic_bc, r.gamma) == (0.003, 0.002, 0.99)
    r = rebrac.resolve(
        rebrac.Args(env="hopper-medium-replay-local", reward="oracle", preset="tuned")
    )
    assert (r.actor_bc, r.critic_bc, r.batch_size) == (0.05, 0.5, 1024)
    assert rebrac.algo_name(r) == "rebrac-tuned"


def test_default_presets_are_corls_configs():
    r = rebrac.resolve(rebrac.Args(env="hopper-medium-replay-v2", reward="ot"))
    assert (r.actor_bc, r.critic_bc, r.batch_size, r.actor_lr, r.critic_lr) == (
        0.05,
        0.5,
        1024,
        1e-3,
        1e-3,
    )
    assert (r.n_layers, r.critic_ln, r.hidden_dim, r.tau, r.policy_freq) == (3, True, 256, 5e-3, 2)
    assert (r.eval_every, r.eval_episodes, r.reward_scale) == (10_000, 10, 1.0)
    r = rebrac.resolve(rebrac.Args(env="antmaze-medium-play-v2"))
    assert (r.actor_bc, r.critic_bc, r.gamma, r.critic_lr, r.reward_scale) == (
        0.001,
        0.0005,
        0.999,
        5e-5,
        100.0,
    )
    assert (r.eval_every, r.eval_episodes) == (50_000, 100)
    r = rebrac.resolve(rebrac.Args(env="relocate-human-v1", reward="segMatch"))
    assert (r.actor_bc, r.critic_bc, r.batch_size, r.actor_lr) == (0.1, 0.01, 256, 3e-4)
    r = rebrac.resolve(rebrac.Args(env="D4RL/pen/human-v2"))
    assert (r.actor_bc, r.critic_bc) == (0.1, 0.5)
    r = rebrac.resolve(rebrac.Args(env="hopper-medium-v2", actor_bc=0.7))  # one override
    assert (r.actor_bc, r.critic_bc) == (0.7, 0.01)
    assert rebrac.algo_name(r) == "rebrac"
    with pytest.raises(bk.UsageError, match="pass --actor-bc and --critic-bc"):
        rebrac.resolve(rebrac.Args(env="mujoco/hopper/simple-v0"))


def test_td3bc_is_the_papers_untuned_reduction_by_default():
    """PAPER p. 24: TD3+BC = ReBRAC with critic coefficient 0 and actor coefficient 1, untuned."""
    for env in ("hopper-medium-v2", "pen-human-v1", "antmaze-umaze-v2"):
        r = rebrac.resolve(rebrac.Args(env=env, td3bc=True, reward="ot"))
        assert (r.actor_bc, r.critic_bc, r.n_layers, r.critic_ln) == (1.0, 0.0, 2, False), env
        assert rebrac.algo_name(r) == "td3bc"
        assert source_of(r).startswith("PAPER p. 24")
    assert (r.critic_lr, r.gamma, r.reward_scale) == (5e-5, 0.99, 100.0)  # AntMaze
    r = rebrac.resolve(rebrac.Args(env="hopper-medium-v2", td3bc=True, preset="tuned"))
    assert (r.actor_bc, r.critic_bc, r.n_layers, r.critic_ln) == (0.05, 0.0, 2, False)
    assert (r.batch_size, r.actor_lr, r.critic_lr, r.gamma) == (256, 3e-4, 3e-4, 0.99)
    assert rebrac.algo_name(r) == "td3bc-tuned"  # the repo's tuned values: their own runs
    r = rebrac.resolve(rebrac.Args(env="antmaze-umaze-v2", td3bc=True, preset="tuned"))
    assert (r.actor_bc, r.critic_lr, r.gamma, r.reward_scale) == (0.4, 5e-5, 0.99, 100.0)


def test_tuned_preset_without_a_table_entry_says_so(capsys):
    """Tables 9-10 have no TemporalOT / Min-Dist entry on pen and AntMaze (nor door, hammer,
    relocate): one line says that CORL's coefficients run with the tuned batch, γ and lr."""
    r = rebrac.resolve(rebrac.Args(env="antmaze-umaze-v2", reward="temporalOT", preset="tuned"))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no temporalOT entry for antmaze-umaze" in err
    assert "actor_bc 0.003, critic_bc 0.002" in err and "γ 0.99" in err
    assert source_of(r) == presets.FALLBACK
    for kw in (
        dict(env="door-human-v1", reward="segMatch"),
        dict(env="pen-human-v1", reward="minDist"),
    ):
        rebrac.resolve(rebrac.Args(preset="tuned", **kw))
        assert "Tables 9-10 have no" in capsys.readouterr().err, kw
    for kw in (
        dict(env="pen-human-v1", reward="segMatch", preset="tuned"),  # Table 10
        dict(env="antmaze-umaze-v2", reward="oracle", preset="tuned"),  # CORL's, as meant
        dict(env="antmaze-umaze-v2", reward="temporalOT"),
    ):  # the default preset
        r = rebrac.resolve(rebrac.Args(**kw))
        assert capsys.readouterr().err == "", kw
    assert source_of(r) == "CORL's ReBRAC config"
    r = rebrac.resolve(rebrac.Args(env="pen-human-v1", reward="segMatch", preset="tuned"))
    assert source_of(r) == "PAPER Table 10"
    r = rebrac.resolve(rebrac.Args(env="pen-human-v1", actor_bc=0.3, critic_bc=0.0))
    assert source_of(r) == "--actor-bc / --critic-bc"


# ----- end to end -----
@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "tiny-hopper.hdf5"
    write_tiny_d4rl(path, obs_dim=11, act_dim=3)
    return path


def cli(tiny: Path, out: Path, *extra: str) -> list[str]:
    base = [sys.executable, str(ROOT / "rebrac.py"), "--env", ENV, "--dataset", str(tiny)]
    return base + ["--out", str(out), *SMALL, *extra]


def check_summary(d: Path, reward: str, steps: int, every: int, algo: str) -> dict:
    summary = json.loads((d / "summary.json").read_text())
    assert summary["steps"] == steps and summary["reward"] == reward and summary["algo"] == algo
    assert [s["step"] for s in summary["normalized_scores"]] == list(range(every, steps + 1, every))
    assert all(math.isfinite(s["normalized_score"]) for s in summary["normalized_scores"])
    assert math.isfinite(summary["normalized_score_avg4"]) and summary["updates_per_second"] > 0
    for k in ("actor_bc", "critic_bc", "batch_size", "gamma", "actor_lr", "critic_lr"):
        assert summary["config"][k] is not None, k
    assert (d / "checkpoint.pt").exists() and list(d.glob("events.out.tfevents.*"))
    return summary


@pytest.mark.slow
@pytest.mark.parametrize(
    "kw, algo, source",
    [({"reward": "minDist"}, "rebrac", "CORL's ReBRAC config"),
     ({"reward": "ot", "preset": "tuned"}, "rebrac-tuned", "PAPER Table 9"),
     ({"reward": "oracle", "td3bc": True}, "td3bc", presets.TD3BC_SOURCE)],
)  # fmt: skip
def test_smoke_runs_in_process(tiny, tmp_path, kw, algo, source):
    result = rebrac.main(small_args(tiny, tmp_path, steps=100, eval_every=50, **kw))
    d = tmp_path / f"{ENV}__{algo}__{kw['reward']}__0"
    summary = check_summary(d, kw["reward"], 100, 50, algo)
    assert result["normalized_scores"] == summary["normalized_scores"]
    extra = {"coefficients_source", "coefficients_dataset"}  # where (actor_bc, critic_bc) are from
    iql_run = iql.Args(env=ENV, dataset=str(tiny), out=str(tmp_path / "iql"), steps=2,
                       eval_every=2, eval_episodes=1, eval_max_steps=5, hidden_dims=(8,),
                       batch_size=8)  # fmt: skip
    iql_keys = set(iql.main(iql_run)) - {"script"}  # iql's names the file (or iql_stacked.py)
    assert set(summary) == iql_keys | extra  # the offline learners' summary keys
    assert summary["coefficients_source"] == source
    assert summary["coefficients_dataset"] == "hopper-medium"  # the config of hopper-medium-v2


def test_oracle_rewards_are_the_datasets_own(tiny, tmp_path):
    """The ReBRAC oracle is ReBRAC's setup: raw rewards (AntMaze x100), not IQL's scaling."""
    args = rebrac.resolve(small_args(tiny, tmp_path))
    buffer = rebrac.load_buffer(args, rebrac.offline_data.dataset_info(ENV))
    data = rebrac.offline_data.load_dataset(ENV, str(tiny))
    torch.testing.assert_close(buffer.rewards, torch.as_tensor(data["rewards"]))
    _, _, reward, _, _, next_act = offline_data.split_batch(buffer.rows, 11, 3)
    torch.testing.assert_close(reward, torch.as_tensor(data["rewards"]))
    torch.testing.assert_close(next_act, torch.as_tensor(data["next_actions"]))


@pytest.mark.slow
def test_cli_smoke_and_resume_after_kill(tiny, tmp_path):
    """Command-line run (segMatch, tuned) = the uninterrupted reference; a second run of the same
    seed is SIGKILLed after its first checkpoint and resumed: both must end bitwise equal."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = ["--reward", "segMatch", "--preset", "tuned", "--steps", "300", "--eval-every", "100"]
    full = subprocess.Popen(cli(tiny, tmp_path / "full", *args), env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    d = lambda name: tmp_path / name / f"{ENV}__rebrac-tuned__segMatch__0"  # noqa: E731
    proc = subprocess.Popen(cli(tiny, tmp_path / "cut", *args), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    while not (d("cut") / "checkpoint.pt").exists() and proc.poll() is None:
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cut = torch.load(d("cut") / "checkpoint.pt", weights_only=True)["progress"]["step"]
    assert cut < 300, "the run finished before it could be killed"
    resumed = subprocess.run(cli(tiny, tmp_path / "cut", *args, "--resume"), env=env,
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    out, err = full.communicate(timeout=120)
    assert full.returncode == 0, err
    assert json.loads(out.strip().splitlines()[-1])["algo"] == "rebrac-tuned"
    s_full = check_summary(d("full"), "segMatch", 300, 100, "rebrac-tuned")
    s_cut = check_summary(d("cut"), "segMatch", 300, 100, "rebrac-tuned")
    assert s_cut["first_losses"] == s_full["first_losses"]
    assert s_cut["normalized_scores"] == s_full["normalized_scores"]
    c_full, c_cut = (torch.load(d(n) / "checkpoint.pt", weights_only=True) for n in ("full", "cut"))
    for name in ("actor", "actor_target", "critic", "critic_target"):
        for k, v in c_full[name].items():
            assert torch.equal(v, c_cut[name][k]), f"{name}.{k}"
    for name in ("actor_opt", "critic_opt"):
        for i, st in c_full[name]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, c_cut[name]["state"][i][k]), f"{name}.{i}.{k}"


def test_grid_runs_every_pair_writes_the_table_and_skips_finished_runs(tiny, tmp_path, monkeypatch):
    monkeypatch.setitem(rebrac_grid.GRIDS, "mujoco", ([0.01, 0.1], [0.0]))
    args = grid_args(tiny, tmp_path, reward="segMatch", steps=40, eval_every=20)
    best = rebrac_grid.grid(args)
    root = tmp_path / f"grid__{ENV}__rebrac-tuned__segMatch"
    table = (root / "grid.md").read_text()
    assert table.count("\n| 0.") == 2 and "(chosen)" in table and (root / "grid.csv").exists()
    assert best["actor_bc"] in (0.01, 0.1) and best["critic_bc"] == 0.0
    summary = root / "actor0.01_critic0" / f"{ENV}__rebrac-tuned__segMatch__0" / "summary.json"
    stamp = summary.stat().st_mtime_ns
    assert rebrac_grid.grid(args) == best and summary.stat().st_mtime_ns == stamp  # skipped


def test_grid_refuses_runs_of_other_settings(tiny, tmp_path, monkeypatch, capsys):
    """Issue 19: a rerun with another --batch-size / --gamma / --steps neither reuses nor
    overwrites the finished grid runs (or the chosen pair): one line, exit 2, another --out."""
    monkeypatch.setitem(rebrac_grid.GRIDS, "mujoco", ([0.01, 0.1], [0.0]))
    args = grid_args(tiny, tmp_path, reward="segMatch", steps=20, eval_every=10)
    rebrac_grid.grid(args)
    root = tmp_path / f"grid__{ENV}__rebrac-tuned__segMatch"
    files = sorted(root.rglob("summary.json")) + [root / "grid.md", root / "grid.csv"]
    stamps = [f.stat().st_mtime_ns for f in files]
    capsys.readouterr()
    same = {"--batch-size": "32", "--gamma": "0.99", "--steps": "20"}
    for flag, value in (("--batch-size", "16"), ("--gamma", "0.9"), ("--steps", "30")):
        asked = {**same, flag: value}
        flags = ["--env", ENV, "--dataset", str(tiny), "--out", str(tmp_path)]
        flags += ["--reward", "segMatch", "--eval-every", "10", "--hidden-dim", "32"]
        flags += ["--eval-episodes", "1", "--eval-max-steps", "20", "--log-every", "50"]
        flags += [x for kv in asked.items() for x in kv]
        monkeypatch.setattr(sys, "argv", ["rebrac_grid.py", *flags])
        with pytest.raises(SystemExit) as exit_info:
            rebrac_grid.cli()
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert "holds a grid run of other settings" in err and "another --out" in err, err
        assert str(root / "actor0.01_critic0") in err
    assert [f.stat().st_mtime_ns for f in files] == stamps  # nothing reused, nothing rewritten


# ----- errors -----
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--batch-size", "-4"], "--batch-size must be >= 1"),
        (["--eval-every", "0"], "--eval-every must be >= 1"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1)"),
        (["--actor-bc", "-1"], "--actor-bc must be >= 0"),
        (["--critic-bc", "nan"], "--critic-bc must be >= 0"),
        (["--tau", "0"], "--tau must be in (0, 1]"),
        (["--env", "hopper-nonsense-v9"], "unknown dataset id"),
        (["--env", "mujoco/hopper/simple-v0"], "pass --actor-bc and --critic-bc"),
    ],
)
def test_clear_errors(flags, message, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["rebrac.py", "--env", ENV, *flags])
    with pytest.raises(SystemExit) as exit_info:
        rebrac.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err


def test_resume_refuses_other_settings(tiny, tmp_path):
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    with pytest.raises(bk.UsageError, match="critic_bc"):
        rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10, critic_bc=0.3, resume=True))
    path = tmp_path / f"{ENV}__rebrac__oracle__0" / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(bk.UsageError, match="not a readable checkpoint"):
        rebrac.main(
            dataclasses.replace(small_args(tiny, tmp_path, steps=20, eval_every=10), resume=True)
        )


# ----- the same numbers as before bookkeeping.py (issue 21) -----
# Recorded from the code before the move to bookkeeping.py (commit 217688c) on the tiny dataset,
# 40 updates, evaluations at 20 and 40, on an Intel Xeon (AVX-512). The full-size comparison
# (summary.json of a 600-update hopper-medium-replay-local run, and resuming the old code's
# checkpoint) was bitwise. ATEN_CPU_CAPABILITY=default moves these numbers by up to 3.4e-7
# (relative); dropping the actor's BC term moves them by 0.15 (OT) and 4.8 (TD3+BC). The
# tolerance is iql's (tests/test_iql.py: RECORDED_REL, measured there).
RECORDED_REL = 2e-5
OLD_CODE = {
    "ot": ({"critic_loss": 116321.046875, "actor_loss": -0.055380187928676605},
           [1.2546904854931566, 1.273851852290312]),
    "td3bc": ({"critic_loss": 6.185678958892822, "actor_loss": -0.1732623279094696},
              [1.24073305238446, 1.2513451320124245]),
}  # fmt: skip


@pytest.mark.recorded
@pytest.mark.parametrize("name, kw", [("ot", {"reward": "ot"}),
                                      ("td3bc", {"reward": "oracle", "td3bc": True})])  # fmt: skip
def test_first_losses_and_scores_are_the_old_codes(tiny, tmp_path, name, kw):
    summary = rebrac.main(small_args(tiny, tmp_path, steps=40, eval_every=20, **kw))
    losses, scores = OLD_CODE[name]
    assert summary["first_losses"] == pytest.approx(losses, rel=RECORDED_REL, abs=0)
    assert [s["normalized_score"] for s in summary["normalized_scores"]] == pytest.approx(
        scores, rel=RECORDED_REL, abs=0
    )


# ----- the run folder, divergence, summary.json and the device (bookkeeping.py) -----
def run_cli(monkeypatch, capsys, *flags: str) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["rebrac.py", *flags])
    capsys.readouterr()  # what ran before
    with pytest.raises(SystemExit) as exit_info:
        rebrac.cli()
    return exit_info.value.code, capsys.readouterr().err


def test_a_second_process_on_a_run_folder_is_refused(tiny, tmp_path):
    """Two identical runs into one --out collided on a fixed checkpoint.pt.tmp: now the second
    is refused in one line while the first holds the folder's lock."""
    import fcntl

    d = tmp_path / f"{ENV}__rebrac__oracle__0"
    d.mkdir()
    with open(d / ".lock", "a") as other:  # another process's lock (another open file)
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(bk.UsageError, match="in use by another process"):
            rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    assert not (d / "checkpoint.pt").exists()


def test_temporary_files_are_named_per_process(tiny, tmp_path, monkeypatch):
    renamed = []
    real = os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: (renamed.append(Path(src)), real(src, dst)))
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    names = {p.name for p in renamed}
    assert {n.rsplit(".", 2)[0] for n in names} >= {"checkpoint.pt", "summary.json"}
    assert all(n.endswith(f".{os.getpid()}.tmp") for n in names), names


def test_a_run_folder_holds_one_configuration(tiny, tmp_path, monkeypatch, capsys):
    """Without --resume, a run of other settings over an existing run is refused (it silently
    replaced summary.json and checkpoint.pt and mixed TensorBoard events); --overwrite replaces."""
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    d = tmp_path / f"{ENV}__rebrac__oracle__0"
    before = (d / "summary.json").read_text()
    flags = ["--env", ENV, "--dataset", str(tiny), "--out", str(tmp_path), *SMALL]
    flags += ["--steps", "20", "--eval-every", "10", "--gamma", "0.5"]
    code, err = run_cli(monkeypatch, capsys, *flags)
    assert code == 2 and err.count("\n") == 1 and "already holds a run" in err, err
    assert "--resume" in err and "--overwrite" in err and "another --out" in err
    assert (d / "summary.json").read_text() == before
    with pytest.raises(bk.UsageError, match="--resume continues a run"):
        rebrac.main(
            small_args(tiny, tmp_path, steps=20, eval_every=10, resume=True, overwrite=True)
        )
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10, gamma=0.5, overwrite=True))
    assert json.loads((d / "summary.json").read_text())["config"]["gamma"] == 0.5
    assert len(list(d.glob("events.out.tfevents.*"))) == 1  # the old run's events went with it


def test_overwrite_removes_only_the_runs_files_and_refuses_a_linked_run_folder(tiny, tmp_path,
                                                                              capsys):  # fmt: skip
    """--overwrite followed links: it emptied a user's folder a run folder linked to, and crashed
    half-way on a link to a folder inside a run folder."""
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    d = tmp_path / f"{ENV}__rebrac__oracle__0"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    (d / "figures").symlink_to(mine)  # a link to a folder, inside the run folder
    capsys.readouterr()
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10, gamma=0.5, overwrite=True))
    assert (d / "figures").is_symlink() and (mine / "thesis.tex").read_text() == "mine"
    assert "--overwrite kept figures in" in capsys.readouterr().err
    assert len(list(d.glob("events.out.tfevents.*"))) == 1
    other = tmp_path / "other"
    other.mkdir()
    (other / d.name).symlink_to(mine)  # the run folder itself is a link to the user's folder
    with pytest.raises(bk.UsageError, match="is a symbolic link .* remove the link") as e:
        rebrac.main(small_args(tiny, other, steps=20, eval_every=10, overwrite=True))
    assert "\n" not in str(e.value) and sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]


def test_resume_of_a_finished_run_writes_nothing(tiny, tmp_path):
    first = rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    d = tmp_path / f"{ENV}__rebrac__oracle__0"
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in d.iterdir()}
    again = rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10, resume=True))
    assert again["normalized_scores"] == first["normalized_scores"]
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in d.iterdir()} == before


def strict_json(path: Path):
    def refuse(constant):
        raise ValueError(f"{path}: bare {constant}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_a_diverging_run_stops_naming_the_step_and_the_loss(tiny, tmp_path, monkeypatch, capsys):
    """--reward-scale 1e300 wrote "normalized_score_avg4": NaN with exit 0: now one line, exit 1."""
    flags = ["--env", ENV, "--dataset", str(tiny), "--out", str(tmp_path), *SMALL]
    code, err = run_cli(monkeypatch, capsys, *flags, "--steps", "100", "--eval-every", "20",
                        "--reward-scale", "1e300")  # fmt: skip
    last = err.strip().splitlines()[-1]
    assert code == 1 and "Traceback" not in err, err
    assert last.startswith("rebrac.py: error: step 20: critic_loss is ") and "not finite" in last
    for summary in tmp_path.rglob("summary.json"):
        strict_json(summary)


def test_summary_json_is_strict_json(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(rebrac.offline_data, "normalized_score", lambda info, ret: math.nan)
    rebrac.main(small_args(tiny, tmp_path, steps=20, eval_every=10))
    summary = strict_json(tmp_path / f"{ENV}__rebrac__oracle__0" / "summary.json")
    assert summary["normalized_score_avg4"] is None
    assert [s["normalized_score"] for s in summary["normalized_scores"]] == [None, None]


@pytest.mark.parametrize("device", ["tpu", "cuda"])
def test_an_unusable_device_is_refused_before_the_data_are_loaded(
    device, tiny, tmp_path, monkeypatch, capsys
):
    if device == "cuda" and torch.cuda.is_available():
        pytest.skip("this torch build has CUDA")

    def no_loading(*a, **kw):
        raise AssertionError("the data were loaded")

    monkeypatch.setattr(rebrac.offline_data, "load_dataset", no_loading)
    flags = ["--env", ENV, "--dataset", str(tiny), "--out", str(tmp_path), "--device", device]
    code, err = run_cli(monkeypatch, capsys, *flags)
    assert code == 2 and err.count("\n") == 1, err
    assert f"--device {device} is not usable here" in err
