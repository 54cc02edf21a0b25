"""Tests of iql_stacked.py, iql.py's many-seeds variant: seed k of a stacked run starts with
exactly the weights of `iql.py --seed k` and agrees with it after a few hundred updates (at a
stated tolerance: an ensemble's batched matmul and nn.Linear round differently); stacked runs write
single-seed folders and resume exactly, also after a kill between two seeds' saves; --compile
runs the same maths; each file refuses the other's checkpoints in one line."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import pytest
import torch
import torch.nn as nn

import bookkeeping as bk
import iql
import iql_stacked as S
from tests.d4rl_fixtures import write_tiny_d4rl
from tests.test_bookkeeping import Args as RunArgs
from tests.test_bookkeeping import release_run_dirs, zero_64_bytes_inside
from tests.test_iql import ENV, assert_same_state, check_summary, run_dir, tiny_args

ROW = 2 * 11 + 3 + 2  # hopper's [obs, act, reward, mask, next_obs]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "tiny-hopper.hdf5"
    write_tiny_d4rl(path, obs_dim=11, act_dim=3)
    return path


def stacked_args(tiny, out, **kw) -> S.Args:
    return tiny_args(tiny, out, S, **kw)


def member(ens: S.EnsembleMLP, k: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Member k's layers as nn.Linear holds them: (weight (out, in), bias (out,))."""
    return [(w[k].T, b[k, 0]) for w, b in zip(ens.weights, ens.biases, strict=True)]


def linears(net: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(m.weight, m.bias) for m in net if isinstance(m, nn.Linear)]


def test_ensemble_members_match_separate_mlps():
    torch.manual_seed(0)
    nets = [iql.mlp(5, 1, (8, 8)) for _ in range(2)]
    ens = S.EnsembleMLP(nets)
    x = torch.randn(4, 5)
    torch.testing.assert_close(ens(x), torch.stack([n(x) for n in nets]))


def test_seed_k_of_a_stacked_run_starts_with_the_weights_of_iql_seed_k():
    """Bitwise: V, the actor (and its log-std), both critics and the Q target of seed k."""
    args = iql.resolve(iql.Args(steps=10, hidden_dims=(32, 32)))
    seeds = (3, 1, 4)
    stacked = S.make_agent(11, 3, S.Args(**dataclasses.asdict(args)), seeds)
    for k, seed in enumerate(seeds):
        plain = iql.make_agent(11, 3, dataclasses.replace(args, seed=seed))
        pairs = [(member(stacked.vf, k), linears(plain.vf)),
                 (member(stacked.actor.net, k), linears(plain.actor.net))]  # fmt: skip
        for twin, ens in ((plain.qf, stacked.qf), (plain.q_target, stacked.q_target)):
            pairs += [(member(ens.net, 2 * k), linears(twin.q1))]
            pairs += [(member(ens.net, 2 * k + 1), linears(twin.q2))]
        for ours, theirs in pairs:
            for (w, b), (w_ref, b_ref) in zip(ours, theirs, strict=True):
                assert torch.equal(w, w_ref) and torch.equal(b, b_ref), (seed, k)
        assert torch.equal(stacked.actor.log_std[k, 0], plain.actor.log_std)


def test_stacked_seeds_update_as_their_plain_runs():
    """On the same batches, each stacked seed's losses and weights follow its plain iql.py agent
    to rounding (rtol 1e-4) over 5 updates; seed_slice / seed_stack of the optimizers."""
    args = iql.resolve(iql.Args(steps=10, hidden_dims=(32, 32)))
    seeds = (3, 1, 4)
    stacked = S.make_agent(11, 3, S.Args(**dataclasses.asdict(args)), seeds)
    plains = [iql.make_agent(11, 3, dataclasses.replace(args, seed=s)) for s in seeds]
    batches = torch.randn(5, 3, 64, ROW)
    batches[..., 11 + 3 + 1] = (batches[..., 11 + 3 + 1] > -1).float()
    for batch in batches:
        losses = iql.update(stacked, batch, args)
        for k, plain in enumerate(plains):
            for name, v in iql.update(plain, batch[k], args).items():
                torch.testing.assert_close(losses[name][k], v, rtol=1e-4, atol=1e-6)
    for k, plain in enumerate(plains):
        for (w, b), (w_ref, b_ref) in zip(member(stacked.actor.net, k), linears(plain.actor.net),
                                          strict=True):  # fmt: skip
            torch.testing.assert_close(w, w_ref, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(b, b_ref, rtol=1e-4, atol=1e-6)
    opt_part = S.seed_slice(stacked.q_opt.state_dict(), 1, 3)
    restacked = S.seed_stack([S.seed_slice(stacked.q_opt.state_dict(), k, 3) for k in range(3)])
    assert torch.equal(
        restacked["state"][0]["exp_avg"], stacked.q_opt.state_dict()["state"][0]["exp_avg"]
    )
    assert opt_part["state"][0]["step"] == 5


# A stacked seed against `iql.py --seed k` after a few hundred updates (tiny data, 32-unit nets):
# the first losses agree to FIRST_REL (measured: <= 3e-7 relative, the rounding of bmm against
# nn.Linear's addmm), the scores of the evaluations at 100 and 200 updates to SCORE_ABS normalized
# points (measured: <= ~0.01; the rounding grows with the updates). A one-term change of a loss
# moves a first loss by 1e-4 or more (RECORDED_REL's note below).
FIRST_REL, SCORE_ABS = 1e-5, 0.5


@pytest.mark.slow
def test_a_stacked_run_agrees_with_plain_iql_runs(tiny, tmp_path):
    stacked = S.main(stacked_args(tiny, tmp_path / "stacked", steps=200, eval_every=100,
                                  log_every=50, seeds=(0, 1)))  # fmt: skip
    for seed, s in zip((0, 1), stacked, strict=True):
        plain = iql.main(tiny_args(tiny, tmp_path / "plain", steps=200, eval_every=100,
                                   log_every=50, seed=seed))  # fmt: skip
        assert plain["first_losses"] == pytest.approx(s["first_losses"], rel=FIRST_REL, abs=0)
        got, want = ([x["normalized_score"] for x in r["normalized_scores"]] for r in (plain, s))
        assert got == pytest.approx(want, abs=SCORE_ABS)
        assert (plain["script"], s["script"]) == ("iql.py", "iql_stacked.py")
        assert plain["algo"] == s["algo"] == "iql"


def test_each_file_resumes_only_its_own_checkpoints(tiny, tmp_path):
    """iql.py's plain networks and iql_stacked.py's ensembles: the other's checkpoint is one line
    naming the file that resumes it."""
    plain = tiny_args(tiny, tmp_path / "plain", steps=20)
    iql.main(plain)
    with pytest.raises(bk.UsageError, match="holds iql.py's networks: resume it with iql.py"):
        S.main(tiny_args(tiny, tmp_path / "plain", S, steps=20, resume=True))
    S.main(stacked_args(tiny, tmp_path / "stacked", steps=20))
    with pytest.raises(bk.UsageError, match="holds iql_stacked.py's networks"):
        iql.main(tiny_args(tiny, tmp_path / "stacked", steps=20, resume=True))


@pytest.mark.parametrize(
    "flags, message",
    [(["--seeds"], "--seeds must be one or more distinct seeds"),
     (["--seeds", "2", "2"], "--seeds must be one or more distinct seeds"),
     (["--track", "--seeds", "0", "1"], "--track follows one run per process")],
)  # fmt: skip
def test_bad_seeds_are_one_line(flags, message, tmp_path, monkeypatch, capsys):
    argv = [
        "iql_stacked.py",
        "--env",
        ENV,
        "--dataset",
        "/nonexistent.hdf5",
        "--out",
        str(tmp_path),
    ]
    monkeypatch.setattr(sys, "argv", [*argv, *flags])
    with pytest.raises(SystemExit) as exit_info:
        S.cli()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_stacked_seeds_write_single_seed_folders_and_resume_exactly(tiny, tmp_path, monkeypatch):
    args = S.Args(env=ENV, dataset=str(tiny), out=str(tmp_path / "full"), seeds=(0, 1),
                    steps=200, eval_every=100, eval_episodes=1, eval_max_steps=20,
                    hidden_dims=(32, 32), batch_size=32, log_every=50)  # fmt: skip
    full = S.main(args)
    assert [s["seed"] for s in full] == [0, 1] and full[0]["first_losses"] != full[1][
        "first_losses"
    ]
    for seed in (0, 1):
        summary = check_summary(run_dir(tmp_path / "full", "oracle", seed), "oracle", 200, 100)
        assert summary["config"]["seed"] == seed
    real = S.evaluate_and_save

    def stop_after_first_evaluation(run, step, train_seconds):
        real(run, step, train_seconds)
        raise KeyboardInterrupt

    monkeypatch.setattr(S, "evaluate_and_save", stop_after_first_evaluation)
    with pytest.raises(KeyboardInterrupt):
        S.main(dataclasses.replace(args, out=str(tmp_path / "cut")))
    monkeypatch.setattr(S, "evaluate_and_save", real)
    S.main(dataclasses.replace(args, out=str(tmp_path / "cut"), resume=True))
    for seed in (0, 1):
        c_full, c_cut = (torch.load(run_dir(tmp_path / n, "oracle", seed) / "checkpoint.pt",
                                    weights_only=True) for n in ("full", "cut"))  # fmt: skip
        assert_same_state(c_full, c_cut)
        assert c_cut["progress"]["history"] == c_full["progress"]["history"]
    # a stacked seed's folder is a single-seed run's: it resumes (here: is done) on its own
    alone = S.main(dataclasses.replace(args, out=str(tmp_path / "cut"), seeds=None, seed=1,
                                         resume=True))  # fmt: skip
    assert alone["normalized_scores"] == full[1]["normalized_scores"]
    with pytest.raises(bk.UsageError, match="distinct"):
        S.main(dataclasses.replace(args, seeds=(2, 2)))


@pytest.mark.slow
def test_a_kill_between_two_stacked_seeds_saves_resumes_exactly(tiny, tmp_path, monkeypatch):
    """Killed after seed 0's save at step 200, before seed 1's: seed 0 keeps its step-100
    checkpoint as checkpoint.prev.pt, and the resume goes on from step 100 for both seeds."""
    args = S.Args(env=ENV, dataset=str(tiny), out=str(tmp_path / "full"), seeds=(0, 1),
                    steps=300, eval_every=100, eval_episodes=1, eval_max_steps=20,
                    hidden_dims=(32, 32), batch_size=32, log_every=50)  # fmt: skip
    full = S.main(args)
    real, saves = S.save_checkpoint, []

    def killed_at_the_second_seed_of_step_200(path, state, a, *rest, **kw):
        if state["progress"]["step"] == 200 and len(saves) == 3:  # seeds 0, 1 at 100; 0 at 200
            raise KeyboardInterrupt
        saves.append(path)
        real(path, state, a, *rest, **kw)

    monkeypatch.setattr(S, "save_checkpoint", killed_at_the_second_seed_of_step_200)
    cut = dataclasses.replace(args, out=str(tmp_path / "cut"))
    with pytest.raises(KeyboardInterrupt):
        S.main(cut)
    monkeypatch.setattr(S, "save_checkpoint", real)
    steps = [torch.load(run_dir(tmp_path / "cut", "oracle", s) / "checkpoint.pt",
                        weights_only=True)["progress"]["step"] for s in (0, 1)]  # fmt: skip
    assert steps == [200, 100]
    resumed = S.main(dataclasses.replace(cut, resume=True))
    for seed in (0, 1):
        assert resumed[seed]["normalized_scores"] == full[seed]["normalized_scores"]
        c_full, c_cut = (torch.load(run_dir(tmp_path / n, "oracle", seed) / "checkpoint.pt",
                                    weights_only=True) for n in ("full", "cut"))  # fmt: skip
        assert_same_state(c_full, c_cut)


@pytest.mark.slow
def test_compiled_losses_equal_eager_ones():
    """--compile runs the same maths (torch.compile of the two loss computations)."""
    args = S.resolve(S.Args(steps=10, hidden_dims=(16, 16)))
    eager, compiled = S.make_agent(11, 3, args, (0, 1)), S.make_agent(11, 3, args, (0, 1))
    compiled_losses = S.loss_functions(True)
    for batch in torch.randn(3, 2, 32, 2 * 11 + 3 + 2):
        expected = iql.update(eager, batch, args)
        got = iql.update(compiled, batch, args, compiled_losses)
        for name, v in expected.items():
            torch.testing.assert_close(got[name], v, rtol=1e-5, atol=1e-6)


# A tiny stacked run's first losses and scores, recorded from iql.py --seeds (now this file)
# before it moved onto bookkeeping.py (commit 217688c) on an Intel Xeon (AVX-512). Another CPU or
# kernel path rounds differently: ATEN_CPU_CAPABILITY=default moves them by up to 4.1e-6
# (relative), an AMD EPYC (AVX2) by 3.5e-6, while a one-term change of a loss moves them by 1e-4
# or more (td_target without the mask: 9.9e-5 on seed 1's critic loss; the mean instead of the
# sum of the two critics' MSEs: 0.5). RECORDED_REL lies between the two. Exactness that is a
# property of the code (resume, the same seed twice) is tested where both sides run in one test.
RECORDED_REL = 2e-5
OLD_CODE_NUMBERS = [
    ({"value_loss": 0.051752179861068726, "actor_loss": 2.0756123065948486,
      "critic_loss": 71287.6484375, "advantage": -0.3179381489753723},
     [0.7506498443876665, 0.7519853909636711]),
    ({"value_loss": 1.140984296798706, "actor_loss": 2.2000811100006104,
      "critic_loss": 70310.265625, "advantage": -1.354037880897522},
     [0.7315679507265873, 0.7339573118018001]),
]  # fmt: skip


@pytest.mark.recorded
def test_numbers_equal_the_old_codes(tiny, tmp_path):
    result = S.main(stacked_args(tiny, tmp_path, reward="segMatch", seeds=(0, 1)))
    for r, (losses, scores) in zip(result, OLD_CODE_NUMBERS, strict=True):
        assert r["first_losses"] == pytest.approx(losses, rel=RECORDED_REL, abs=0)
        got = [s["normalized_score"] for s in r["normalized_scores"]]
        assert got == pytest.approx(scores, rel=RECORDED_REL, abs=0)
    for seed, (losses, scores) in enumerate(OLD_CODE_NUMBERS):  # plain iql.py: to rounding too
        r = iql.main(tiny_args(tiny, tmp_path / "plain", reward="segMatch", seed=seed))
        assert r["first_losses"] == pytest.approx(losses, rel=RECORDED_REL, abs=0)
        got = [s["normalized_score"] for s in r["normalized_scores"]]
        assert got == pytest.approx(scores, rel=RECORDED_REL, abs=0)


def test_a_corrupt_previous_checkpoint_does_not_block_a_stacked_resume(tiny, tmp_path, capsys):
    """Every seed's checkpoint.pt is at step 40: seed 0's unreadable checkpoint.prev.pt (step 20)
    is not needed, only named."""
    args = stacked_args(tiny, tmp_path, seeds=(0, 1))
    full = S.main(args)
    prev = run_dir(tmp_path, "oracle", 0) / "checkpoint.prev.pt"
    prev.write_bytes(prev.read_bytes()[:1000])
    capsys.readouterr()
    again = S.main(dataclasses.replace(args, resume=True))
    assert [s["normalized_scores"] for s in again] == [s["normalized_scores"] for s in full]
    err = capsys.readouterr().err
    assert f"iql_stacked.py: note: {prev} is not a readable checkpoint" in err
    assert "delete" not in err


# ----- PREVIOUS and the step matching of a stacked resume (moved from bookkeeping.py) -----
def test_a_kill_between_the_hash_and_the_rename_leaves_a_good_checkpoint(tmp_path, monkeypatch):
    """The hash file lists the new file's hash and the one it replaces: a kill after the hash
    file, before the checkpoint's rename (alone, with keep_previous, or twice) resumes."""
    args, real = RunArgs(), os.replace
    S.save_checkpoint(tmp_path, {"step": 1}, args, keep_previous=True)
    S.save_checkpoint(tmp_path, {"step": 2}, args, keep_previous=True)

    def killed_before(name):
        def replace(src, dst):
            if Path(dst).name == name:
                raise KeyboardInterrupt
            real(src, dst)

        return replace

    def steps() -> list[int | None]:
        bk._HASHES.clear()  # as a new process sees them
        paths = [tmp_path / bk.CHECKPOINT, tmp_path / bk.PREVIOUS]
        return [bk.load_checkpoint(p, args)["step"] if p.exists() else None for p in paths]

    for name, keep, saved, after in (("checkpoint.prev.pt", True, 3, [2, 1]),
                                     ("checkpoint.pt", False, 4, [2, 1]),
                                     ("checkpoint.pt", False, 5, [2, 1]),  # killed twice
                                     ("checkpoint.pt", True, 6, [None, 2])):  # fmt: skip
        monkeypatch.setattr(os, "replace", killed_before(name))
        with pytest.raises(KeyboardInterrupt):
            S.save_checkpoint(tmp_path, {"step": saved}, args, keep_previous=keep)
        monkeypatch.setattr(os, "replace", real)
        assert steps() == after, name
    S.save_checkpoint(tmp_path, {"step": 7}, args, keep_previous=True)
    assert steps() == [7, 2]


def stacked_run(tmp_path: Path, steps: list[list[int]]) -> tuple[list[Path], list[RunArgs]]:
    """Two stacked seeds' folders with checkpoints saved at `steps` (per seed, in order)."""
    folders = [tmp_path / f"env__algo__ot__{seed}" for seed in (0, 1)]
    for folder, saves in zip(folders, steps, strict=True):
        folder.mkdir()
        for step in saves:
            S.save_checkpoint(folder, {"progress": {"step": step}}, RunArgs(), keep_previous=True)
    return folders, [RunArgs(resume=True), RunArgs(resume=True)]


def test_a_corrupt_previous_checkpoint_leaves_a_stacked_resume_the_good_ones(tmp_path, capsys):
    folders, args = stacked_run(tmp_path, [[100, 200], [100, 200]])
    prev = folders[0] / bk.PREVIOUS
    prev.write_bytes(prev.read_bytes()[:100])  # unreadable
    ckpts = S.claim_and_resume_seeds(folders, args, "x.py")
    assert [c["progress"]["step"] for c in ckpts] == [200, 200]
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"x.py: note: {prev} is not a readable checkpoint") and "\n" not in err
    assert "delete it" not in err
    release_run_dirs()
    # a corrupt latest checkpoint: the seeds' previous ones still meet at step 100
    (tmp_path / "b").mkdir()
    folders2, args2 = stacked_run(tmp_path / "b", [[100, 200], [100, 200]])
    zero_64_bytes_inside(folders2[1] / bk.CHECKPOINT)
    ckpts = S.claim_and_resume_seeds(folders2, args2, "x.py")
    assert [c["progress"]["step"] for c in ckpts] == [100, 100]
    assert "checkpoint.pt is not a readable checkpoint (corrupt" in capsys.readouterr().err
    release_run_dirs()


def test_a_corrupt_checkpoint_the_seeds_need_is_named(tmp_path):
    """Killed between two seeds' saves (seed 0 at 200, seed 1 at 100): seed 0's checkpoint at 100
    is the one they share; corrupt, it is named, and the seeds resume on their own."""
    folders, args = stacked_run(tmp_path, [[100, 200], [100]])
    prev = folders[0] / bk.PREVIOUS
    zero_64_bytes_inside(prev)
    with pytest.raises(bk.UsageError) as e:
        S.claim_and_resume_seeds(folders, args, "x.py")
    message = str(e.value)
    assert message.startswith(f"--resume: {prev} is not a readable checkpoint (corrupt")
    assert "different steps [100, 200]" in message and "on its own" in message
    assert "delete it" not in message and "\n" not in message
    release_run_dirs()


def test_stacked_seed_state_slices_and_stacks_back():
    """seed_slice / seed_stack: seed k's rows of every member-axis tensor; scalars stay."""
    net = torch.nn.Linear(2, 3)
    stacked = {"w": torch.arange(12.0).reshape(4, 3), "step": torch.tensor(7.0), "lr": 0.1}
    parts = [S.seed_slice(stacked, k, 2) for k in range(2)]
    assert parts[1]["w"].tolist() == [[6.0, 7.0, 8.0], [9.0, 10.0, 11.0]]
    assert parts[0]["step"].item() == 7.0 and parts[0]["lr"] == 0.1
    back = S.seed_stack(parts)
    assert torch.equal(back["w"], stacked["w"]) and back["lr"] == 0.1
    state = net.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in S.seed_stack([state]).items())
