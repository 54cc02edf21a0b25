"""The offline learners' evaluation envs, read by offline_data.py (whose make_env picks one for a
dataset): D4RL's Adroit scoring on gymnasium-robotics' Adroit envs, and D4RL's AntMaze evaluation
rebuilt on gymnasium-robotics' AntMaze by editing its MuJoCo ant model, with the geometry that maps
D4RL's maze frame onto gymnasium-robotics'. gymnasium-robotics is optional: imported where used.

- D4RLAdroit: gymnasium-robotics' `AdroitHand*-v1` with D4RL's reward and termination.
- make_d4rl_antmaze / D4RLAntMaze: D4RL's AntMaze files evaluate in a D4RL-frame AntMaze (D4RL's
  maps, start, goal, success radius, ant gear, time step and contacts).
- The AntMaze geometry (D4RL_MAZES, d4rl_shift, minari_start_xy): D4RL's maps in D4RL's frame and
  in gymnasium-robotics' (Minari's AntMaze data were recorded in the latter).

Nothing here reads a dataset; this module imports nothing else of the project.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium as gym
import numpy as np

# ----- AntMaze geometry: D4RL's maps in D4RL's and in gymnasium-robotics' frame -----
# Measured on D4RL's maze_env.py and gymnasium-robotics 1.4.2's AntMaze (tests/test_envs.py).
# D4RL's evaluation maps (d4rl/locomotion/maze_env.py), row 0 first (1 wall, 0 free,
# r start, g goal); play and diverse share the map of their size.
D4RL_MAZES = {
    "umaze": ("11111", "1r001", "11101", "1g001", "11111"),
    "medium": (
        "11111111",
        "1r011001",
        "10010001",
        "11000111",
        "10010001",
        "10100101",
        "100010g1",
        "11111111",
    ),
    "large": (
        "111111111111",
        "1r0001000001",
        "101101010101",
        "100000010001",
        "101111011101",
        "100101000001",
        "110101010111",
        "100100010g01",
        "111111111111",
    ),
}
MAZE_CELL = 4.0  # metres per map cell (maze_size_scaling), in both frames
# Minari's D4RL/antmaze/*-v1 were recorded on umaze's map with its rows reversed and on the stock
# medium/large maps, which keep D4RL's row order and so are mirrored in y relative to D4RL.
_MINARI_ROWS_REVERSED = {"umaze": True, "medium": False, "large": False}


def maze_cell(rows, letter: str) -> tuple[int, int]:
    """(row, column) of the one cell marked `letter` ("r" or "g") in a map."""
    cells = [(i, j) for i, row in enumerate(rows) for j, c in enumerate(row) if c == letter]
    if len(cells) != 1:
        raise ValueError(f"a maze map needs exactly one {letter!r} cell, found {len(cells)}")
    return cells[0]


def d4rl_cell_xy(i: int, j: int) -> np.ndarray:
    """The centre of cell (row i, column j) in D4RL's maze frame: x grows with the column, y with
    the row, and the origin is the centre of the start cell (1, 1)."""
    return MAZE_CELL * np.array([j - 1.0, i - 1.0])


def gr_cell_xy(i: int, j: int, n_rows: int, n_cols: int) -> np.ndarray:
    """Centre of cell (row i, column j) of the map gymnasium-robotics was given: the maze is
    centred at (0, 0) and y decreases as the row grows."""
    x = (j + 0.5) * MAZE_CELL - n_cols * MAZE_CELL / 2
    y = n_rows * MAZE_CELL / 2 - (i + 0.5) * MAZE_CELL
    return np.array([x, y])


def d4rl_shift(maze: str) -> np.ndarray:
    """(dx, dy) with xy_D4RL = xy_GR + (dx, dy) when gymnasium-robotics gets D4RL's map with its
    rows reversed: 4 (n_cols / 2 - 1.5, n_rows / 2 - 1.5), i.e. (4, 4), (10, 10), (18, 12)."""
    rows = D4RL_MAZES[maze]
    return MAZE_CELL * np.array([len(rows[0]) / 2 - 1.5, len(rows) / 2 - 1.5])


def minari_start_xy(maze: str) -> tuple[float, float]:
    """Centre of D4RL's start cell in the frame of Minari's AntMaze data (the map as Minari
    recorded it): (-4, -4) umaze, (-10, 10) medium, (-18, 12) large."""
    rows = D4RL_MAZES[maze][:: -1 if _MINARI_ROWS_REVERSED[maze] else 1]
    i, j = maze_cell(rows, "r")
    x, y = gr_cell_xy(i, j, len(rows), len(rows[0]))
    return float(x), float(y)


def import_robotics(env_name: str):
    """gymnasium-robotics, its envs registered with gymnasium, or a clear ImportError."""
    try:
        import gymnasium_robotics
    except ImportError as e:
        raise ImportError(
            f"{env_name} needs gymnasium-robotics: pip install 'gymnasium-robotics==1.4.2'"
        ) from e
    gym.register_envs(gymnasium_robotics)
    return gymnasium_robotics


# ----- Adroit: gymnasium-robotics' AdroitHand*-v1 with D4RL's reward and termination -----
ADROIT_TASKS = ("pen", "door", "hammer", "relocate")  # D4RL's Adroit tasks
# Where the palm-to-object vector sits in D4RL's observation (same layout in gymnasium-robotics).
_PALM_TO_OBJECT = {
    "door": lambda o: o[35:38],  # palm_pos - handle_pos
    "hammer": lambda o: o[33:36] - o[36:39],  # palm_pos, hammer (obj) pos
    "relocate": lambda o: o[30:33],  # palm_pos - obj_pos
}
PEN_Z = 26  # index of the pen's height in the pen observation (obj_pos = o[24:27])
PEN_DROP_HEIGHT = 0.075  # D4RL's pen_v0: the episode ends when the pen falls below this


class D4RLAdroit(gym.Wrapper):
    """gymnasium-robotics' AdroitHand{Pen,Door,Hammer,Relocate}-v1 (1.4.2) as D4RL scored them.

    Checked against D4RL's mujoco-py envs (d4rl/hand_manipulation_suite/*_v0.py, the envs of the
    -v0 and -v1 files, and of Minari's D4RL/* ports, whose rewards and references are D4RL's):
    - Observation layout: the same (pen 45, door 39, hammer 46, relocate 39 dims, as ENVS); so are
      the action scaling, frame skip 5 and the reset distributions.
    - Horizon: D4RL's is 100 for pen, 200 for the others; gymnasium-robotics registers 200 for
      pen too, so make_env passes ENVS' horizon.
    - Reward: door, hammer and relocate in 1.4.2 add +0.1 |palm - object| where D4RL subtracts it
      (gymnasium-robotics PR #220, fixed only in the v2 envs of 1.4.3); the returns that D4RL's
      reference scores normalise are D4RL's, so this wrapper subtracts 0.2 |palm - object|.
    - Termination: D4RL's pen ends the episode when the pen drops (height < 0.075, the step that
      pays the -5 penalty); gymnasium-robotics never terminates: this wrapper ends it.
    - Success (D4RL's goal_achieved, gymnasium-robotics' info["success"]) is the same test in both
      and does not enter the score, which is the return only.
    DEVIATION (remains): MuJoCo 3 instead of mujoco-py's MuJoCo 2.0 and gymnasium-robotics' port
    of the DAPG models: close, not bit-identical dynamics.
    """

    def __init__(self, env, task: str):
        super().__init__(env)
        if task not in ADROIT_TASKS:
            raise ValueError(f"unknown Adroit task {task!r}; choose one of {ADROIT_TASKS}")
        self.task = task

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.task in _PALM_TO_OBJECT:
            reward = float(reward) - 0.2 * float(np.linalg.norm(_PALM_TO_OBJECT[self.task](obs)))
        if self.task == "pen":
            terminated = terminated or bool(obs[PEN_Z] < PEN_DROP_HEIGHT)
        return obs, reward, terminated, truncated, info


# ----- AntMaze for D4RL's files: a D4RL-frame env built on gymnasium-robotics -----
GR_ANT_XML = ("envs", "mujoco", "assets", "ant.xml")  # gymnasium-robotics' ant, in its package
# D4RL's ant (d4rl/locomotion/assets/ant.xml), where D4RL's ant differs from gymnasium-robotics'
# (gear 150, ctrl +-1, 0.01 s, MuJoCo's default contacts). D4RL has gear 1 with ctrl +-30 and
# scales the policy's [-1, 1] actions x30; we choose gear 30 with ctrl +-1 instead: the same
# torque 30 a and the same clipping, with no action wrapper and the datasets' [-1, 1] actions.
D4RL_ANT = {"gear": "30", "ctrlrange": "-1 1", "timestep": "0.02"}
D4RL_ANT_CONTACT = {"solref": ".02 1", "solimp": ".8 .8 .01"}
D4RL_FRAME_SKIP = 5  # x 0.02 s: 0.1 s per step (gymnasium-robotics: 0.05 s)
D4RL_SUCCESS_RADIUS = 0.5  # gymnasium-robotics: 0.45
D4RL_GOAL_NOISE = (1.0, 0.5)  # goal = goal cell centre + U(0, 1) + U(0, 0.5) per axis
D4RL_QPOS_NOISE = 0.1  # start: U(-0.1, 0.1) on every qpos entry
D4RL_QVEL_NOISE = 0.1  # start: N(0, 0.1) on qvel


def _d4rl_ant_model(src: Path) -> str:
    """gymnasium-robotics' ant model `src` with D4RL's gear, time step and contacts, as XML."""
    root = ET.parse(src).getroot()
    option, geom, motors = root.find("option"), root.find("default/geom"), root.iter("motor")
    motors = list(motors)
    if option is None or geom is None or len(motors) != 8:
        raise ValueError(f"{src} is not the 8-motor ant model this code edits")
    option.set("timestep", D4RL_ANT["timestep"])
    for key, value in D4RL_ANT_CONTACT.items():
        geom.set(key, value)
    for motor in motors:
        motor.set("gear", D4RL_ANT["gear"])
        motor.set("ctrlrange", D4RL_ANT["ctrlrange"])
    return ET.tostring(root, encoding="unicode")


def d4rl_ant_xml() -> str:
    """Path of the D4RL ant model (_d4rl_ant_model), made from the installed gymnasium-robotics'
    ant.xml and written once per content to the temp directory (no third-party file is copied
    into this repository)."""
    robotics = import_robotics("D4RLAntMaze")
    text = _d4rl_ant_model(Path(robotics.__file__).parent.joinpath(*GR_ANT_XML))
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    out = Path(tempfile.gettempdir()) / f"otirl_d4rl_ant_{digest}.xml"
    if not out.exists():
        tmp = out.with_name(f"{out.name}.{os.getpid()}.part")
        tmp.write_text(text)
        tmp.replace(out)  # atomic: concurrent runs never read a half-written file
    return str(out)


class D4RLAntMaze(gym.Wrapper):
    """gymnasium-robotics' AntMaze (v5 class) as D4RL's antmaze-*-v2 evaluation, in D4RL's frame.

    Built by make_d4rl_antmaze from facts measured on both sources (tests/test_envs.py):
    - Maze: D4RL's map with its rows reversed, so that the frames differ by a shift only,
      xy_D4RL = xy_GR + d4rl_shift(maze); the walls sit where D4RL's map puts them.
    - Start: D4RL's (0, 0) + U(-0.1, 0.1) on every qpos entry, N(0, 0.1) on qvel.
    - Goal: D4RL's goal cell centre + U(0, 1) + U(0, 0.5) per axis, resampled each reset.
    - Observation: D4RL's 29 dims, qpos[0:15] (xy in D4RL's frame) ⊕ qvel[0:14], no contact forces.
    - Reward 1, and the episode ends, when ||xy - goal|| <= 0.5 (D4RL frame); truncation by the
      TimeLimit at 700 (umaze) / 1000 steps. Flipping over does not end an episode.
    - Ant: d4rl_ant_xml, D4RL's torque 30 a, 0.02 s x 5 frames = 0.1 s per step, D4RL's contact
      solref/solimp.
    DEVIATION (remains): MuJoCo 3.3 instead of mujoco-py's MuJoCo 2.x, so rollouts are close to,
    not identical with, D4RL's; the walls are gymnasium-robotics' boxes (4 m cells); the model's
    cosmetics (colours, camera) are gymnasium-robotics'; gymnasium-robotics' own reset draws (its
    start and goal, replaced here) consume the random stream, so a seed gives other episodes than
    D4RL's. The base env's own success test (0.45) cannot end an episode before ours (0.5).
    """

    def __init__(self, env, maze: str):
        super().__init__(env)
        if env.observation_space["observation"].shape != (27,):
            raise ValueError(
                "D4RLAntMaze needs the 27-dim ant observation without contact forces "
                "(include_cfrc_ext_in_observation=False)"
            )
        self.shift = d4rl_shift(maze)
        self.goal_cell_xy = d4rl_cell_xy(*maze_cell(D4RL_MAZES[maze], "g"))
        self.goal = self.goal_cell_xy.copy()  # in D4RL's frame
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (29,), np.float64)

    def reset(self, *, seed=None, options=None):
        self.env.reset(seed=seed, options=options)
        maze = self.env.unwrapped
        rng = maze.np_random
        self.goal = self.goal_cell_xy + sum(rng.uniform(0.0, u, 2) for u in D4RL_GOAL_NOISE)
        maze.goal = self.goal - self.shift
        maze.update_target_site_pos()
        ant = maze.ant_env
        qpos = ant.init_qpos.copy()
        qpos[:2] = -self.shift  # D4RL's (0, 0)
        qpos += rng.uniform(-D4RL_QPOS_NOISE, D4RL_QPOS_NOISE, ant.model.nq)
        qvel = ant.init_qvel + D4RL_QVEL_NOISE * rng.standard_normal(ant.model.nv)
        ant.set_state(qpos, qvel)
        return self._observation(), {"goal": self.goal.copy()}

    def step(self, action):
        _, _, _, truncated, info = self.env.step(action)
        obs = self._observation()
        success = bool(np.linalg.norm(obs[:2] - self.goal) <= D4RL_SUCCESS_RADIUS)
        info = {**info, "success": success, "goal": self.goal.copy()}
        return obs, float(success), success, truncated, info

    def _observation(self) -> np.ndarray:
        """achieved_goal + shift ⊕ observation of gymnasium-robotics: qpos[0:15], qvel[0:14]."""
        data = self.env.unwrapped.data
        return np.concatenate([data.qpos[:2] + self.shift, data.qpos[2:15], data.qvel[:14]])


def _gr_map(rows) -> list[list]:
    """A map of D4RL_MAZES as gymnasium-robotics' maze_map (ints for walls and free cells)."""
    return [[int(c) if c in "01" else c for c in row] for row in rows]


def make_d4rl_antmaze(maze: str, max_episode_steps: int):
    """D4RLAntMaze of `maze` ("umaze", "medium" or "large") inside a TimeLimit."""
    if maze not in D4RL_MAZES:
        raise ValueError(f"unknown D4RL maze {maze!r}; choose one of {sorted(D4RL_MAZES)}")
    import_robotics(f"D4RLAntMaze-{maze}")
    from gymnasium_robotics.envs.maze.ant_maze_v5 import AntMazeEnv

    base = AntMazeEnv(
        maze_map=_gr_map(D4RL_MAZES[maze][::-1]),
        continuing_task=False,
        xml_file=d4rl_ant_xml(),
        frame_skip=D4RL_FRAME_SKIP,
        include_cfrc_ext_in_observation=False,
    )
    return gym.wrappers.TimeLimit(D4RLAntMaze(base, maze), max_episode_steps)
