"""Evaluation envs (offline_data.make_env, and offline_envs.py behind it): the 23 paper datasets'
envs, the D4RL-frame AntMaze (start, goal, walls, success, ant dynamics), D4RL's Adroit reward and
termination, Minari's recorded AntMaze env, the frame-independent AntMaze expert rule, and an IQL
smoke run on a tiny D4RL-format AntMaze file. Expected positions are written out by hand from
D4RL's maps (d4rl/locomotion/maze_env.py): cell (row i, column j) is centred at (4(j-1), 4(i-1))."""

import mujoco
import numpy as np
import pytest
from d4rl_fixtures import write_tiny_d4rl

import offline_data as od
import offline_envs as oe
import otirl_min as om

# The paper's 23 datasets: 9 MuJoCo-v2, 8 Adroit-v1, 6 AntMaze-v2.
PAPER_IDS = [
    *(f"{e}-{s}-v2" for e in ("hopper", "halfcheetah", "walker2d")
      for s in ("medium", "medium-replay", "medium-expert")),
    *(f"{e}-{s}-v1" for e in ("pen", "door", "hammer", "relocate") for s in ("human", "cloned")),
    *(f"antmaze-{m}-v2" for m in ("umaze", "umaze-diverse", "medium-play", "medium-diverse",
                                  "large-play", "large-diverse")),
]  # fmt: skip
MAZE_IDS = {"umaze": "antmaze-umaze-v2", "medium": "antmaze-medium-play-v2"}
MAZE_IDS["large"] = "antmaze-large-diverse-v2"
GOAL_CELL_XY = {"umaze": (0, 8), "medium": (20, 20), "large": (32, 24)}  # D4RL's frame
# Spot cells (D4RL frame xy) of D4RL's maps: walls, and free cells (start/goal included).
WALLS = {
    "umaze": [(-4, -4), (0, 4), (4, 4)],
    "medium": [(8, 0), (0, 8), (4, 16), (24, 20)],
    "large": [(4, 4), (8, 24), (16, 12), (40, 24)],
}
FREE = {
    "umaze": [(0, 0), (8, 4), (0, 8)],
    "medium": [(0, 0), (4, 0), (4, 8), (20, 20)],
    "large": [(0, 0), (12, 0), (20, 8), (32, 24)],
}


@pytest.fixture
def robotics():
    return pytest.importorskip("gymnasium_robotics")


def d4rl_env(maze: str):
    return od.make_env(od.dataset_info(MAZE_IDS[maze]))


def stand_at(env, maze: str, xy_d4rl) -> None:
    """Put the ant upright and at rest at `xy_d4rl` (D4RL frame)."""
    ant = env.unwrapped.ant_env
    qpos, qvel = ant.init_qpos.copy(), np.zeros(ant.model.nv)
    qpos[:2] = np.asarray(xy_d4rl) - oe.d4rl_shift(maze)
    ant.set_state(qpos, qvel)


# ----- every paper dataset -----
@pytest.mark.parametrize("name", PAPER_IDS)
def test_paper_eval_env_constructs_and_steps(robotics, name):
    info = od.dataset_info(name)
    env = od.make_env(info, seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (info.obs_dim,) and env.action_space.shape == (info.act_dim,)
    obs, r, terminated, truncated, _ = env.step(env.action_space.sample())
    assert obs.shape == (info.obs_dim,) and np.isfinite(obs).all() and np.isfinite(r)
    env.close()


# ----- D4RL-frame AntMaze -----
@pytest.mark.parametrize("maze", sorted(MAZE_IDS))
def test_d4rl_antmaze_start_and_goal(robotics, maze):
    env = d4rl_env(maze)
    box_low = np.array(GOAL_CELL_XY[maze], dtype=float)
    goals = []
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert obs.shape == (29,) and np.abs(obs[:2]).max() <= 0.1  # D4RL: (0, 0) + U(-0.1, 0.1)
        goal = info["goal"]
        assert (goal >= box_low).all() and (goal <= box_low + 1.5).all()  # + U(0, 1) + U(0, 0.5)
        base = env.unwrapped  # gymnasium-robotics' frame: goal and target site shifted back
        np.testing.assert_allclose(base.goal + oe.d4rl_shift(maze), goal)
        np.testing.assert_allclose(base.model.site_pos[base.target_site_id][:2], base.goal)
        np.testing.assert_allclose(obs[:2], base.data.qpos[:2] + oe.d4rl_shift(maze))
        np.testing.assert_allclose(obs[2:], np.r_[base.data.qpos[2:15], base.data.qvel[:14]])
        goals.append(goal)
    assert len({tuple(g) for g in goals}) == 5  # resampled at each reset
    obs2, _ = env.reset(seed=4)
    np.testing.assert_array_equal(obs2, obs)  # a seed fixes the episode


@pytest.mark.parametrize("maze", sorted(MAZE_IDS))
def test_d4rl_antmaze_walls_sit_where_d4rl_puts_them(robotics, maze):
    model = d4rl_env(maze).unwrapped.model
    shift = oe.d4rl_shift(maze)
    blocks = [
        g
        for g in range(model.ngeom)
        if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("block_")
    ]
    walls = {tuple(np.round(model.geom_pos[g][:2] + shift, 6)) for g in blocks}
    assert len(walls) == sum(row.count("1") for row in oe.D4RL_MAZES[maze])
    assert all(tuple(float(v) for v in xy) in walls for xy in WALLS[maze])
    assert not any(tuple(float(v) for v in xy) in walls for xy in FREE[maze])
    np.testing.assert_allclose(model.geom_size[blocks[0]][:2], [2.0, 2.0])  # 4 m cells


@pytest.mark.parametrize("maze", sorted(MAZE_IDS))
def test_d4rl_antmaze_success_next_to_goal(robotics, maze):
    env = d4rl_env(maze)
    _, info = env.reset(seed=0)
    stand_at(env, maze, info["goal"] + [-0.47, 0.0])  # inside D4RL's 0.5, outside gymnasium's 0.45
    _, r, terminated, truncated, step_info = env.step(np.zeros(8))
    assert (r, terminated, truncated, step_info["success"]) == (1.0, True, False, True)
    _, info = env.reset(seed=1)
    stand_at(env, maze, info["goal"] + [-0.7, 0.0])
    _, r, terminated, _, _ = env.step(np.zeros(8))
    assert (r, terminated) == (0.0, False)


def test_d4rl_antmaze_truncates_at_700_steps(robotics):
    env = d4rl_env("umaze")
    env.reset(seed=0)
    for t in range(1, 701):
        _, r, terminated, truncated, _ = env.step(np.zeros(8))
        assert r == 0.0 and not terminated and truncated == (t == 700)
    assert od.dataset_info("antmaze-large-play-v2").max_episode_steps == 1000
    assert od.dataset_info("antmaze-umaze-v0").env_name == "D4RLAntMaze-umaze"  # v0 files too


def test_d4rl_ant_has_d4rl_gear_and_time_step(robotics):
    env = d4rl_env("medium")
    model, ant = env.unwrapped.model, env.unwrapped.ant_env
    np.testing.assert_array_equal(model.actuator_gear[:, 0], np.full(8, 30.0))
    np.testing.assert_array_equal(model.actuator_ctrlrange, np.tile([-1.0, 1.0], (8, 1)))
    assert model.opt.timestep == pytest.approx(0.02) and ant.frame_skip == 5
    assert ant.dt == pytest.approx(0.1)  # D4RL: 0.1 s per step (gymnasium-robotics: 0.05 s)
    ant_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "torso_geom")
    np.testing.assert_allclose(model.geom_solref[ant_geom], [0.02, 1.0])
    np.testing.assert_allclose(model.geom_solimp[ant_geom][:3], [0.8, 0.8, 0.01])
    env.reset(seed=0)
    a = np.linspace(-1.0, 1.0, 8)
    env.step(a)
    dofs = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    np.testing.assert_allclose(env.unwrapped.data.qfrc_actuator[dofs], 30.0 * a)  # torque 30 a
    assert env.action_space.low.min() == -1.0 and env.action_space.high.max() == 1.0


def test_d4rl_antmaze_rejects_unknown_maze(robotics):
    with pytest.raises(ValueError, match="unknown D4RL maze 'tiny'"):
        oe.make_d4rl_antmaze("tiny", 10)


# ----- Adroit -----
def _palm_to_object(base, task: str) -> float:
    """|palm - object| of D4RL's reward, read from the simulator (not from the observation)."""
    d = base.data
    if task == "door":
        palm, obj = d.site_xpos[base.grasp_site_id], d.site_xpos[base.handle_site_id]
    else:
        palm, obj = d.site_xpos[base.S_grasp_site_id], d.xpos[base.obj_body_id]
    return float(np.linalg.norm(palm - obj))


@pytest.mark.parametrize("task", ["door", "hammer", "relocate"])
def test_adroit_reward_has_d4rl_sign(robotics, task):
    import gymnasium as gym

    info = od.dataset_info(f"{task}-human-v1")
    ours, raw = od.make_env(info), gym.make(info.env_name)
    ours.reset(seed=3)
    raw.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        a = rng.uniform(-1, 1, info.act_dim)
        _, r_ours, *_ = ours.step(a)
        _, r_raw, *_ = raw.step(a)
        # D4RL: -0.1 |palm - object|; gymnasium-robotics 1.4.2: +0.1 |palm - object|
        d = _palm_to_object(raw.unwrapped, task)
        assert r_ours == pytest.approx(r_raw - 0.2 * d, abs=1e-9) and d > 0


def test_adroit_pen_ends_when_dropped_and_horizons(robotics):
    env = od.make_env(od.dataset_info("pen-cloned-v1"))
    env.reset(seed=0)
    _, _, terminated, _, _ = env.step(np.zeros(24))
    assert not terminated
    base = env.unwrapped
    qpos = base.data.qpos.copy()
    slides = [mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_JOINT, f"OBJT{c}") for c in "xyz"]
    vertical = max(slides, key=lambda j: abs(base.data.xaxis[j][2]))  # the pen's world-z slide
    qpos[base.model.jnt_qposadr[vertical]] -= 0.5 * np.sign(base.data.xaxis[vertical][2])
    base.set_state(qpos, base.data.qvel.copy())
    obs, r, terminated, _, _ = env.step(np.zeros(24))
    assert obs[oe.PEN_Z] < oe.PEN_DROP_HEIGHT and terminated and r < -4  # D4RL's -5 drop penalty
    horizons = {t: od.make_env(od.dataset_info(f"{t}-human-v1")).spec.max_episode_steps
                for t in ("pen", "door", "hammer", "relocate")}  # fmt: skip
    assert horizons == {"pen": 100, "door": 200, "hammer": 200, "relocate": 200}


# ----- Minari AntMaze -----
@pytest.mark.filterwarnings("ignore::UserWarning")  # minari's metadata advice for a test dataset
def test_minari_antmaze_evaluates_in_recorded_env(robotics, tmp_path, monkeypatch):
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    recorded_map = [[int(c) if c in "01" else c for c in row] for row in oe.D4RL_MAZES["umaze"]]
    recorded_map = recorded_map[::-1]  # Minari's umaze: D4RL's map with its rows reversed
    env = gym.make("AntMaze_UMaze-v4", maze_map=recorded_map, continuing_task=True)
    rng = np.random.default_rng(0)
    obs = {k: rng.normal(size=(4, n)) for k, n in (("achieved_goal", 2), ("observation", 27))}
    obs["desired_goal"] = np.zeros((4, 2))
    episode = EpisodeBuffer(
        id=0,
        observations=obs,
        actions=rng.uniform(-1, 1, (3, 8)).astype(np.float32),
        rewards=np.zeros(3),
        terminations=np.zeros(3, bool),
        truncations=np.array([False, False, True]),
        infos={},
    )
    minari.create_dataset_from_buffers(
        "D4RL/antmaze/umaze-v1", [episode], env=env, algorithm_name="test", author="t",
        author_email="t@t", code_permalink="t",
    )  # fmt: skip
    info = od.dataset_info("D4RL/antmaze/umaze-v1")
    assert info.start_xy == (-4.0, -4.0)  # D4RL's (0, 0) - (4, 4)
    ev = od.make_env(info)
    assert ev.unwrapped.maze.maze_map == recorded_map and not ev.unwrapped.continuing_task
    for seed in range(3):  # the recorded reset cell is D4RL's start: start_xy +- 1 m noise
        obs, _ = ev.reset(seed=seed)
        assert obs.shape == (29,) and np.abs(obs[:2] - info.start_xy).max() <= 1.0
    assert od.dataset_info("D4RL/antmaze/medium-diverse-v1").start_xy == (-10.0, 10.0)
    assert od.dataset_info("D4RL/antmaze/large-play-v1").start_xy == (-18.0, 12.0)
    assert od.dataset_info("antmaze-large-play-v2").start_xy == (0.0, 0.0)


# ----- AntMaze expert rule -----
def test_antmaze_expert_rule_is_frame_independent(tmp_path):
    write_tiny_d4rl(tmp_path / "maze.hdf5", episode_lengths=(5, 4, 6, 5, 3),
                    terminal_last=(False, True, False, True, False), antmaze=True)  # fmt: skip
    d = od.load_dataset("antmaze-umaze-v2", path=str(tmp_path / "maze.hdf5"))
    start = np.array([-18.0, 12.0])  # e.g. large's D4RL start in gymnasium-robotics' frame
    shifted = {**d, "observations": d["observations"].copy()}
    shifted["observations"][:, :2] += start
    n = len(d["traj_bounds"]) - 1
    same_frame = om.select_experts(d, "antmaze", n)
    assert om.select_experts(shifted, "antmaze", n, start_xy=start).tolist() == same_frame.tolist()
    assert om.select_experts(d, "antmaze", n, start_xy=(0, 0)).tolist() == same_frame.tolist()
    # OTR's origin rule on the shifted copy ranks by return: a different pick.
    assert om.select_experts(shifted, "antmaze", 1)[0] != same_frame[0]
    _, stats = om.relabel(shifted, "segMatch", "antmaze", verbose=False, start_xy=start)
    assert stats["expert_indices"] == [int(same_frame[0])]
    with pytest.raises(ValueError, match="start_xy must be two finite numbers"):
        om.select_experts(d, "antmaze", 1, start_xy=(0.0, np.nan))


# ----- IQL on a D4RL-format AntMaze file -----
@pytest.mark.slow
def test_iql_smoke_on_tiny_d4rl_antmaze(robotics, tmp_path):
    import iql

    path = tmp_path / "tiny-antmaze.hdf5"
    write_tiny_d4rl(path, antmaze=True)
    args = iql.Args(env="antmaze-umaze-v2", dataset=str(path), out=str(tmp_path / "runs"),
                    reward="ot", steps=100, eval_every=50, eval_episodes=1, eval_max_steps=20,
                    log_every=50, hidden_dims=(32, 32), batch_size=32)  # fmt: skip
    result = iql.main(args)
    scores = [s["normalized_score"] for s in result["normalized_scores"]]
    assert [s["step"] for s in result["normalized_scores"]] == [50, 100]
    assert all(s in (0.0, 100.0) for s in scores)  # AntMaze returns are 0 or 1
