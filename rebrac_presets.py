"""rebrac.py's presets: CORL's per-dataset ReBRAC configs, the paper's tuned coefficients
(Tables 9-10, App. A.3) and TD3+BC's (Table 8), and the rule that picks among them.

A table a reader looks up, not the algorithm: rebrac.py's `resolve` fills the flags left None from
`preset(args, info)`, and records `coefficients_source` in summary.json.
"""

from __future__ import annotations

IRL = ("ot", "temporalOT", "segMatch", "minDist")  # Table 9's column order (Table 10: ot, segMatch)

# ===== CORL's configs (configs/offline/rebrac == tinkoff-ai/ReBRAC configs/rebrac) =====
# Per domain: batch, actor lr, critic lr, γ, oracle reward scale (CORL's normalize_reward).
DOMAIN = {
    "mujoco": dict(batch_size=1024, actor_lr=1e-3, critic_lr=1e-3, gamma=0.99, reward_scale=1.0),
    "adroit": dict(batch_size=256, actor_lr=3e-4, critic_lr=3e-4, gamma=0.99, reward_scale=1.0),
    "antmaze": dict(batch_size=256, actor_lr=3e-4, critic_lr=5e-5, gamma=0.999, reward_scale=100.0),
}
# (actor_bc, critic_bc) per dataset, CORL's ReBRAC configs.
# fmt: off
CORL = {
    "halfcheetah-random": (0.001, 0.1), "halfcheetah-medium": (0.001, 0.01),
    "halfcheetah-expert": (0.01, 0.01), "halfcheetah-medium-expert": (0.01, 0.1),
    "halfcheetah-medium-replay": (0.01, 0.001),
    "hopper-random": (0.001, 0.01), "hopper-medium": (0.01, 0.01), "hopper-expert": (0.1, 0.1),
    "hopper-medium-expert": (0.1, 0.01), "hopper-medium-replay": (0.05, 0.5),
    "walker2d-random": (0.01, 0.0), "walker2d-medium": (0.05, 0.1), "walker2d-expert": (0.01, 0.5),
    "walker2d-medium-expert": (0.01, 0.01), "walker2d-medium-replay": (0.05, 0.01),
    "pen-human": (0.1, 0.5), "pen-cloned": (0.05, 0.5), "pen-expert": (0.01, 0.01),
    "door-human": (0.1, 0.1), "door-cloned": (0.01, 0.1), "door-expert": (0.05, 0.01),
    "hammer-human": (0.01, 0.5), "hammer-cloned": (0.1, 0.5), "hammer-expert": (0.01, 0.01),
    "relocate-human": (0.1, 0.01), "relocate-cloned": (0.1, 0.01), "relocate-expert": (0.05, 0.01),
    "antmaze-umaze": (0.003, 0.002), "antmaze-umaze-diverse": (0.003, 0.001),
    "antmaze-medium-play": (0.001, 0.0005), "antmaze-medium-diverse": (0.001, 0.0),
    "antmaze-large-play": (0.002, 0.001), "antmaze-large-diverse": (0.002, 0.002),
}
# fmt: on
# PAPER: Table 9 (MuJoCo; OT, TemporalOT, Seg-match, Min-Dist) and Table 10 (pen, AntMaze; OT,
# Seg-match): (actor_bc, critic_bc) per (dataset, reward). Table 10 calls antmaze-umaze
# "antmaze-umaze-play".
T9 = {
    "hopper-medium-replay": [(0.01, 0.5), (0.01, 0.5), (0.1, 0.001), (0.01, 0.5)],
    "hopper-medium": [(0.01, 0.1), (0.01, 0), (0.05, 0.5), (0.01, 0.5)],
    "hopper-medium-expert": [(0.05, 0.1), (0.05, 0.5), (0.5, 0.001), (0.1, 0)],
    "halfcheetah-medium-replay": [(0.001, 0.5), (0.001, 0.5), (0.01, 0.5), (0.001, 0.1)],
    "halfcheetah-medium": [(0.001, 0.5), (0.001, 0.5), (0.05, 0.001), (0.001, 0.1)],
    "halfcheetah-medium-expert": [(0.01, 0.001), (0.01, 0), (0.05, 0.5), (0.01, 0)],
    "walker2d-medium-replay": [(0.1, 0.5), (0.05, 0.5), (0.05, 0.5), (0.01, 0.1)],
    "walker2d-medium": [(0.05, 0.5), (0.01, 0.5), (0.05, 0.5), (0.01, 0.1)],
    "walker2d-medium-expert": [(0.05, 0.1), (0.01, 0.1), (0.01, 0.01), (0.01, 0.001)],
}
T10 = {
    "pen-human": [(0.01, 0.001), (0.1, 0.01)],
    "pen-cloned": [(0.05, 0.5), (0.1, 0.1)],
    "antmaze-umaze": [(0.01, 0.001), (0.01, 0.001)],
    "antmaze-umaze-diverse": [(0.1, 0.01), (0.01, 0.1)],
    "antmaze-medium-play": [(0.001, 0.001), (0.01, 0.001)],
    "antmaze-medium-diverse": [(0.002, 0.1), (0.01, 0.1)],
    "antmaze-large-play": [(0.001, 0), (0.002, 0.1)],
    "antmaze-large-diverse": [(0.001, 0.001), (0.002, 0.001)],
}
TUNED = {
    **{(d, r): c for d, cs in T9.items() for r, c in zip(IRL, cs, strict=True)},
    **{(d, r): c for d, cs in T10.items() for r, c in zip(("ot", "segMatch"), cs, strict=True)},
}
# TD3+BC (Table 8). PAPER p. 24: TD3+BC is "a reduction to an untuned primitive ReBRAC", critic
# coefficient 0 and actor coefficient 1, without ReBRAC's larger nets, batch and LayerNorm: so
# --td3bc runs the ReBRAC code with (actor_bc, critic_bc) = TD3BC_PAPER, 2 hidden layers, no
# LayerNorm, batch 256, lr 3e-4 (AntMaze critic lr 5e-5, γ 0.99, rewards x100, as the ReBRAC
# repo's configs/td3_bc). `--td3bc --preset tuned` takes that repo's tuned actor_bc per dataset
# (below) instead. Neither is CORL's separate td3_bc.py (α = 2.5, Q1 only, normalized states,
# AntMaze r − 1), which `--td3bc --actor-bc 0.133 --normalize-states` approaches on hopper
# (β_a = 1/(α·act_dim)).
TD3BC_PAPER = (1.0, 0.0)
TD3BC_SOURCE = "PAPER p. 24: TD3+BC as untuned ReBRAC, β_a 1, β_c 0"
# fmt: off
TD3BC = {
    "halfcheetah-random": 0.001, "halfcheetah-medium": 0.01, "halfcheetah-expert": 0.4,
    "halfcheetah-medium-expert": 0.1, "halfcheetah-medium-replay": 0.05,
    "hopper-random": 0.4, "hopper-medium": 0.05, "hopper-expert": 0.1,
    "hopper-medium-expert": 0.4, "hopper-medium-replay": 0.4,
    "walker2d-random": 0.001, "walker2d-medium": 0.4, "walker2d-expert": 0.05,
    "walker2d-medium-expert": 0.05, "walker2d-medium-replay": 0.1,
    "pen-human": 0.1, "pen-cloned": 0.4, "pen-expert": 0.4, "door-human": 0.1,
    "door-cloned": 0.4, "door-expert": 0.1, "hammer-human": 0.4, "hammer-cloned": 0.4,
    "hammer-expert": 0.4, "relocate-human": 0.1, "relocate-cloned": 0.1, "relocate-expert": 0.4,
    "antmaze-umaze": 0.4, "antmaze-umaze-diverse": 0.4, "antmaze-medium-play": 0.003,
    "antmaze-medium-diverse": 0.003, "antmaze-large-play": 0.003, "antmaze-large-diverse": 0.003,
}
# fmt: on
# PAPER: "evaluation criterion the same as IQL": every 1e4 updates x 10 episodes, AntMaze 5e4 x
# 100 (CORL's ReBRAC evaluates every 5e3 x 10); avg4 of the last four.
EVAL = {"mujoco": (10_000, 10), "adroit": (10_000, 10), "antmaze": (50_000, 100)}


def preset_key(info) -> str:
    """The config name of a dataset id: hopper-medium-replay-v2 / -local / Minari -> D4RL's."""
    if info.minari_id is not None:  # mujoco/hopper/medium-v0, D4RL/pen/human-v2, D4RL/antmaze/..
        env, kind = info.name.split("/")[1:]
        return f"{env}-{kind.rsplit('-v', 1)[0]}"
    if info.name.endswith("-local"):
        return info.name.removesuffix("-local")
    return info.name.rsplit("-", 1)[0]  # drop D4RL's -v2 / -v1 / -v0


# Where the preset's (actor_bc, critic_bc) came from: in summary.json as coefficients_source.
FLAGS = "--actor-bc / --critic-bc"  # coefficients_source of coefficients given as flags
FALLBACK = "CORL's ReBRAC config: Tables 9-10 have no entry, with the tuned preset's batch, γ, lr"


def coefficients(args, info) -> tuple[tuple[float, float], str]:
    """(actor_bc, critic_bc) of the chosen preset for this dataset and reward, and their source
    (ValueError if no table has them)."""
    key = preset_key(info)
    table = "Table 9" if key in T9 else "Table 10"
    if args.td3bc and args.preset == "default":
        found, source = TD3BC_PAPER, TD3BC_SOURCE
    elif args.td3bc:
        found = (TD3BC[key], 0.0) if key in TD3BC else None
        source = "the ReBRAC repo's tuned configs/td3_bc"
    elif args.preset == "tuned" and (key, args.reward) in TUNED:
        found, source = TUNED[(key, args.reward)], f"PAPER {table}"
    else:
        # PAPER: Tables 9-10 have no oracle entry (the paper's oracle column is ReBRAC's own tuned
        # config), no door/hammer/relocate and no TemporalOT/Min-Dist outside MuJoCo; there we use
        # CORL's coefficients, which is what "untuned" meant for Table 5.
        found, source = CORL.get(key), "CORL's ReBRAC config"
        if args.preset == "tuned" and args.reward != "oracle":
            source = FALLBACK
    if found is None:
        algo = ("td3bc" if args.td3bc else "rebrac") + ("-tuned" if args.preset == "tuned" else "")
        raise ValueError(
            f"no {algo} coefficients for {info.name} (config {key!r}); "
            "pass --actor-bc and --critic-bc"
        )
    return found, source


def coefficients_source(args, info) -> str:
    """Where a resolved run's (actor_bc, critic_bc) came from: its preset's source, or the flags
    (summary.json's coefficients_source)."""
    try:
        found, source = coefficients(args, info)
    except ValueError:
        return FLAGS
    return source if found == (args.actor_bc, args.critic_bc) else FLAGS


def preset(args, info) -> tuple[dict, str | None]:
    """The values the preset gives the flags left None (CORL's config, or with --preset tuned
    App. A.3's changes and Tables 9-10's coefficients; --td3bc: p. 24's TD3+BC), and the source
    of its (actor_bc, critic_bc) (None when both flags are given)."""
    values = dict(DOMAIN[info.domain], n_layers=3, critic_ln=True)
    values["eval_every"], values["eval_episodes"] = EVAL[info.domain]
    if args.td3bc:
        values.update(batch_size=256, actor_lr=3e-4, n_layers=2, critic_ln=False)
        values.update(critic_lr=5e-5 if info.domain == "antmaze" else 3e-4, gamma=0.99)
    elif args.preset == "tuned" and args.reward != "oracle":
        # PAPER: App. A.3, MuJoCo batch 256; AntMaze γ 0.99 and lr 3e-4 for actor and critic
        # (γ 0.999 "is incompatible" with the dense IRL rewards).
        if info.domain == "mujoco":
            values["batch_size"] = 256
        if info.domain == "antmaze":
            values.update(gamma=0.99, actor_lr=3e-4, critic_lr=3e-4)
    source = None
    if args.actor_bc is None or args.critic_bc is None:
        (values["actor_bc"], values["critic_bc"]), source = coefficients(args, info)
    return values, source
