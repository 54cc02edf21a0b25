"""IQL with many seeds in one process: iql.py's speed variant (CleanRL's convention, one file per
variant). Read iql.py first: this file imports its Args, losses and `update` step unchanged.

`--seeds s_1 .. s_S` stacks S independent runs on the networks' member axis (S members, 2S for the
critics, seed-major): one batched matmul per layer serves every seed, each seed draws its own
batches, and Adam, being elementwise, keeps the seeds independent; the seeds share no parameter,
so summing their losses leaves each seed's gradients its own. Seed k starts with exactly the
weights of `iql.py --seed k` (its networks are built by iql.networks and copied in) and writes the
run folder, summary.json and checkpoint.pt of a single-seed run (its checkpoint holds the
ensemble's slice of that seed: resume it with this file, `--seeds k` or `--seed k`). Without
--seeds, --seed alone is S = 1. `--compile` torch.compiles the two loss computations (needs a C++
compiler; ~1 min). torch.func's stacking of nn.Sequential MLPs (vmap) ran 1.3x slower eager,
2.4-2.9x compiled (benchmarks/iql_update.py --func). Numbers: docs/iql.md "Many seeds".

Example: python iql_stacked.py --env hopper-medium-replay-local --reward segMatch --seeds 0 1 2
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import bookkeeping as bk
import iql
import offline_data
from iql import ALGO, REWARDS, algo_name  # noqa: F401  (run_plan.py reads a learner's names)

SCRIPT = "iql_stacked.py"


@dataclass
class Args(iql.Args):
    seeds: tuple[int, ...] | None = None  # train these seeds stacked in one process (--seed unused)
    compile: bool = False  # torch.compile the loss computations (needs a C++ compiler; ~1 min)


# ===== Ensemble networks: a leading member axis, one batched matmul per layer =====
class EnsembleMLP(nn.Module):
    """`n` independent MLPs, one batched matmul per layer: x (B, in) or (n, B, in) -> (n, B, out);
    dropout after each hidden ReLU (training only). Member k holds the weights of mlps[k]."""

    def __init__(self, mlps: list[nn.Sequential], dropout: float = 0.0):
        super().__init__()
        layers = [[m for m in net if isinstance(m, nn.Linear)] for net in mlps]
        layers = list(zip(*layers, strict=True))  # per layer: its n Linears
        self.weights = nn.ParameterList(torch.stack([m.weight.T for m in ls]) for ls in layers)
        self.biases = nn.ParameterList(torch.stack([m.bias[None] for m in ls]) for ls in layers)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        weights, biases = list(self.weights), list(self.biases)
        if members is not None:  # not in training: a sliced parameter's backward costs a pass
            weights, biases = [w[members] for w in weights], [b[members] for b in biases]
        x = x.expand(len(weights[0]), *x.shape) if x.dim() == 2 else x
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            # bmm, then the bias: --compile fuses `+ b` into the ReLU (baddbmm would copy b first);
            # in place, as bmm's backward needs only x and w; b in x's dtype under bf16 autocast
            x = torch.bmm(x, w)
            x.add_(b.to(x.dtype))
            if i < len(weights) - 1:
                x = F.dropout(x.relu_(), self.dropout, self.training)
        return x.float()  # float32 also under --precision bf16


class TwinQ(nn.Module):
    """Twin Q per seed: (obs, act) of shape (S, B, ·) -> (S, 2, B); from S iql.TwinQ."""

    def __init__(self, per_seed: list[iql.TwinQ]):
        super().__init__()
        self.net = EnsembleMLP([q for twin in per_seed for q in (twin.q1, twin.q2)])

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1).repeat_interleave(2, dim=0)  # seed-major: s1q1, s1q2, ..
        return self.net(x).squeeze(-1).unflatten(0, (-1, 2))


class GaussianPolicy(nn.Module):
    """iql.GaussianPolicy per seed: obs (S, B, d) -> mean (S, B, a), log-std (S, 1, a)."""

    def __init__(self, per_seed: list[iql.GaussianPolicy], dropout: float):
        super().__init__()
        self.net = EnsembleMLP([p.net for p in per_seed], dropout)
        self.log_std = nn.Parameter(torch.stack([p.log_std.detach()[None] for p in per_seed]))

    def forward(self, obs: torch.Tensor, members: slice | None = None):
        """`members`: some seeds only."""
        log_std = self.log_std if members is None else self.log_std[members]
        log_std = log_std.clamp(iql.LOG_STD_MIN, iql.LOG_STD_MAX)
        return torch.tanh(self.net(obs, members)), log_std

    @torch.no_grad()
    def act(self, obs: np.ndarray, mean: torch.Tensor, std: torch.Tensor, k: int = 0) -> np.ndarray:
        """Deterministic (mode) action of seed k for evaluation, on normalized observations."""
        x = (torch.as_tensor(obs, dtype=torch.float32, device=mean.device) - mean) / std
        return self(x[None, None], slice(k, k + 1))[0][0, 0].clamp(-1.0, 1.0).cpu().numpy()


def make_agent(obs_dim: int, act_dim: int, args: Args, seeds: tuple[int, ...] = (0,)) -> iql.Agent:
    """iql.make_agent on S = len(seeds) stacked seeds: seed k's members are copies of the
    networks of `iql.py --seed k` (iql.networks under that seed)."""
    per_seed = [iql.networks(obs_dim, act_dim, dataclasses.replace(args, seed=s)) for s in seeds]
    vfs, actors, qfs = zip(*per_seed, strict=True)
    nets = EnsembleMLP(list(vfs)), GaussianPolicy(list(actors), args.actor_dropout), TwinQ(qfs)
    return iql.make_agent(obs_dim, act_dim, args, nets)


@functools.cache
def loss_functions(compiled: bool):
    """iql's two loss computations, or with --compile their torch.compile'd forms (which fuse each
    bias add with its ReLU and the losses' elementwise maths, after ~30-60 s of compiling: 1.1x
    at S = 5, docs/iql.md "Update speed"; compiling Adam and Polyak gained nothing)."""
    fns = (iql.value_losses, iql.policy_and_q_losses)
    return tuple(torch.compile(f) for f in fns) if compiled else fns


# ===== Stacked checkpoints: each seed's slice of the ensembles, Adam and scheduler; PREVIOUS =====
def seed_slice(state, k: int, n_seeds: int):
    """Seed k's part of a stacked run's state_dict (modules, Adam, scheduler): every tensor with a
    member axis of n_seeds·m rows keeps its m rows of seed k; scalars (Adam's step) stay."""
    if isinstance(state, dict):
        return {key: seed_slice(v, k, n_seeds) for key, v in state.items()}
    if isinstance(state, torch.Tensor) and state.dim() > 0:
        m = state.shape[0] // n_seeds
        return state[k * m : (k + 1) * m].clone()
    return state


def seed_stack(states: list):
    """The inverse of seed_slice: per-seed state_dicts -> one stacked state_dict."""
    first = states[0]
    if isinstance(first, dict):
        return {key: seed_stack([s[key] for s in states]) for key in first}
    if isinstance(first, torch.Tensor) and first.dim() > 0:
        return torch.cat(states)
    return first


def save_checkpoint(folder: Path, state: dict, args: Args, keep_previous: bool) -> None:
    """bookkeeping.save_checkpoint; with keep_previous (S > 1 seeds, saved one after another) the
    checkpoint it replaces stays as PREVIOUS, so that a kill between two seeds' saves leaves every
    seed a checkpoint at one common step."""
    path = folder / bk.CHECKPOINT
    if keep_previous and path.exists():
        bk.rename_hashed(path, folder / bk.PREVIOUS)
    bk.save_checkpoint(folder, state, args)


def claim_and_resume_seeds(folders: list[Path], args: list[Args], prog: str = SCRIPT):
    """bookkeeping.claim_and_resume for S stacked seeds (one run folder each, with that seed's
    `args`): their checkpoints, all at one step, or None for a fresh start. Each seed's latest
    checkpoint and its PREVIOUS one are candidates; a corrupt one is left out, named in a note,
    when the others still give every seed one common step; else it is refused."""
    for d, a in zip(folders, args, strict=True):
        bk.claim_run_dir(d, a, prog)
    saved = [[d / n for n in (bk.CHECKPOINT, bk.PREVIOUS) if (d / n).exists()] for d in folders]
    if not args[0].resume or not any(saved):
        if args[0].resume:
            shown = ", ".join(map(str, folders))
            print(f"{prog}: no checkpoint in {shown}: starting afresh", file=sys.stderr)
        return None
    if not all(saved):
        missing = [str(d) for d, s in zip(folders, saved, strict=True) if not s]
        raise bk.UsageError(
            f"--resume: no checkpoint in {missing}; resume those seeds on their own"
        )
    loaded, bad = [], []  # each seed's good checkpoints; the corrupt ones
    for paths, a in zip(saved, args, strict=True):
        good = []
        for p in paths:
            try:
                good.append(bk.check_settings(bk.read_checkpoint(p, a.device, prog), a, UNCHECKED))
            except bk.Corrupt as e:
                bad.append(e)
        if not good:  # this seed has no checkpoint left: its (latest) one's error
            raise bad[-len(paths)]
        loaded.append(good)
    for e in bad:
        print(f"{prog}: note: {e.problem}; resuming from the other checkpoints", file=sys.stderr)
    if len(loaded) == 1:  # one seed: its latest good checkpoint
        return [loaded[0][0]]
    # Each seed's checkpoints by step: resume at the latest step every seed has (a kill between
    # two seeds' saves leaves them one save apart).
    by_step = [{c["progress"]["step"]: c for c in cs} for cs in loaded]
    common = set.intersection(*(set(b) for b in by_step))
    if not common:
        steps = sorted({max(b) for b in by_step})
        if bad:  # the one that would have matched them
            problems = "; ".join(e.problem for e in bad)
            raise bk.UsageError(f"--resume: {problems}, and the seeds' other checkpoints are at "
                                f"different steps {steps}: resume each seed on its own (--seed), "
                                "or start again with --overwrite")  # fmt: skip
        raise bk.UsageError(f"--resume: the seeds' checkpoints are at different steps {steps}")
    return [b[max(common)] for b in by_step]


# ===== Training: S seeds, each writing its own run folder =====
@dataclass
class SeedRun:
    """What one seed writes in its run folder."""

    args: Args  # the run's flags, with this seed
    folder: Path  # <out>/<env>__iql__<reward>__<seed>/
    gen: torch.Generator  # its batch sampler
    env: object  # its gymnasium evaluation env
    writer: SummaryWriter
    progress: dict  # step, evaluations, timings: saved in its checkpoint


@dataclass
class Run:
    args: Args
    info: offline_data.DatasetInfo
    agent: iql.Agent
    buffer: offline_data.Buffer
    seeds: list[SeedRun]
    started: float  # time.perf_counter() when this process started the run


def save(run: Run) -> list[dict]:
    """Each seed's checkpoint (its slice of the networks, optimizers, its RNGs, progress and the
    rewards trained on) and summary.json, atomically; returns the summaries."""
    nets = {name: getattr(run.agent, name).state_dict() for name in iql.Agent.STATE}
    S, summaries = len(run.seeds), []
    for k, s in enumerate(run.seeds):
        p = s.progress
        p["wall_seconds"] = p["wall_before"] + time.perf_counter() - run.started
        state = seed_slice(nets, k, S) | dict(rng=bk.rng_state(s.args.device, s.gen), progress=p)
        state |= dict(rewards=run.buffer.rewards, data_hash=run.buffer.data_hash)
        save_checkpoint(s.folder, state, s.args, keep_previous=S > 1)
        summaries.append(iql.summary(s.args, p, SCRIPT))
        bk.write_summary(s.folder, summaries[-1])
    return summaries


@torch.no_grad()
def evaluate_and_save(run: Run, step: int, train_seconds: float) -> list[float]:
    """Each seed's deterministic policy over --eval-episodes in its own env (PAPER: D4RL normalized
    score), then the checkpoints; returns the scores."""
    t_eval, actor, b, scores = time.perf_counter(), run.agent.actor.eval(), run.buffer, []
    for k, s in enumerate(run.seeds):
        a = s.args
        policy = functools.partial(actor.act, mean=b.obs_mean, std=b.obs_std, k=k)
        score, ret = offline_data.evaluate_score(run.info, s.env, policy, a.eval_episodes,
                                                 (a.seed, step), a.eval_max_steps)  # fmt: skip
        s.progress["history"].append({"step": step, "normalized_score": score, "return": ret})
        bk.log_scalars(s.writer, step, {}, normalized_score=score, episodic_return=ret)
        scores.append(score)
    actor.train()
    for s in run.seeds:
        s.progress["step"] = step
        s.progress["train_seconds"] += train_seconds
        s.progress["eval_seconds"] += time.perf_counter() - t_eval
    save(run)
    return scores


def sample_batch(run: Run) -> torch.Tensor:
    """(S, B, row): each seed's own batch, drawn with its own sampler."""
    rows, b = run.buffer.rows, run.args.batch_size
    idx = [torch.randint(len(rows), (b,), generator=s.gen, device=rows.device) for s in run.seeds]
    return rows[torch.stack(idx)]


def train(run: Run) -> None:
    args, start = run.args, run.seeds[0].progress["step"]
    seeds = ",".join(str(s.args.seed) for s in run.seeds)
    bar = bk.progress_bar(args.steps, start, f"{args.env} {args.reward} seed {seeds}")
    t0, n0, sps = time.perf_counter(), start, 0.0
    losses_fns = loss_functions(args.compile)
    with bar:  # closed (its line ended) also when a check stops the run
        for step in range(start + 1, args.steps + 1):
            losses = iql.update(run.agent, sample_batch(run), args, losses_fns)
            if step == 1:  # kept in summary.json: same seed -> same first losses
                for k, s in enumerate(run.seeds):
                    s.progress["first_losses"] = {name: v[k].item() for name, v in losses.items()}
            if step % args.log_every == 0 or step == args.steps:
                bk.check_finite(losses, step)
                sps = (step - n0) / (time.perf_counter() - t0)
                lr = run.agent.scheduler.get_last_lr()[0]
                for k, s in enumerate(run.seeds):
                    seed_losses = {name: v[k] for name, v in losses.items()}
                    bk.log_scalars(s.writer, step, seed_losses, actor_lr=lr, SPS=sps)
                bar.update(step - bar.n)
                bar.set_postfix(SPS=f"{sps:.0f}", refresh=False)
            if step % args.eval_every == 0 or step == args.steps:
                scores = evaluate_and_save(run, step, time.perf_counter() - t0)
                bar.set_postfix(SPS=f"{sps:.0f}", score=" ".join(f"{x:.1f}" for x in scores))
                t0, n0 = time.perf_counter(), step


def start_run(args: Args) -> Run:
    """Resolve flags, claim each seed's run folder, load (or resume) everything, open outputs."""
    started, args = time.perf_counter(), resolve(args)
    bk.setup_device(args, args.deterministic)
    info = offline_data.dataset_info(args.env)
    per_seed = [dataclasses.replace(args, seed=s, seeds=None) for s in args.seeds or (args.seed,)]
    folders = [bk.run_folder(a.out, a.env, ALGO, a.reward, a.seed) for a in per_seed]
    ckpts = claim_and_resume_seeds(folders, per_seed)
    seeds = tuple(a.seed for a in per_seed)
    bk.seed_everything(seeds[0])
    buffer = iql.load_buffer(args, info, ckpts)
    agent = make_agent(info.obs_dim, info.act_dim, args, seeds)
    gens = [torch.Generator(device=args.device).manual_seed(s) for s in seeds]
    if ckpts is None:
        bk.seed_everything(seeds[0])  # dropout draws from here, as in a single-seed run
        labeled = dict(
            labeling_seconds=buffer.label_info["labeling_seconds"],
            label_info=json.dumps(buffer.label_info, default=bk.jsonable),
        )
        progress = [bk.new_progress(**labeled) for _ in seeds]
    else:
        for ckpt, folder in zip(ckpts, folders, strict=True):
            iql.check_networks(ckpt, agent.vf, folder, "iql.py")
        for name in iql.Agent.STATE:
            getattr(agent, name).load_state_dict(seed_stack([c[name] for c in ckpts]))
        for gen, ckpt in zip(gens, ckpts, strict=True):
            bk.set_rng_state(ckpt["rng"], args.device, gen)
        progress = [c["progress"] for c in ckpts]
    outputs = []
    for a, folder, gen, p in zip(per_seed, folders, gens, progress, strict=True):
        p["wall_before"] = p["wall_seconds"]
        env, writer = offline_data.make_env(info, seed=a.seed), bk.open_writer(folder, a, p["step"])
        outputs.append(SeedRun(a, folder, gen, env, writer, p))
    return Run(args, info, agent, buffer, outputs, started)


def main(args: Args) -> dict | list[dict]:
    """Train IQL as configured by `args`; return the summary (with --seeds: one per seed), also
    written to each seed's summary.json."""
    run = start_run(args)
    finished = [bk.finished_summary(s.folder, s.progress["step"], args.steps) for s in run.seeds]
    train(run)  # --resume of a finished run: nothing to train, its summaries are read
    for s in run.seeds:
        bk.close_writer(s.writer, s.args)
        s.env.close()
    summaries = finished if None not in finished else save(run)
    return summaries if args.seeds else summaries[0]


def cli() -> None:
    with bk.one_line_errors(SCRIPT):
        result = main(tyro.cli(Args))
    keys = ("env", "reward", "seed", "steps", "normalized_score_avg4")
    for summary_k in result if isinstance(result, list) else [result]:
        print(json.dumps({k: summary_k[k] for k in keys}))


# ===== Flags: iql.py's, and --seeds =====
CHECKS = {
    "seeds": (
        "one or more distinct seeds in [0, 2**32)",
        lambda v: len(v) == len(set(v)) > 0 and all(0 <= s < 2**32 for s in v),
    ),
}
UNCHECKED = iql.UNCHECKED | {"seeds", "compile"}  # with bookkeeping's: resuming may change these


def resolve(args: Args) -> Args:
    """iql.resolve (the presets, every check), then --seeds and --track with them."""
    bk.check_flags(args, CHECKS)
    bk.check_tracking(args, runs=len(args.seeds or ()))
    return iql.resolve(args)


if __name__ == "__main__":
    cli()
