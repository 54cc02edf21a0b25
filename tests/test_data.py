"""Offline data path (offline_data.py): the registry, D4RL/Minari loading, local builds, envs."""

import ast
import json
import os
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from d4rl_fixtures import reference_qlearning, write_tiny_d4rl

import offline_data as od

REAL_DOWNLOAD = od._download
ROOT = Path(__file__).resolve().parent.parent
KEYS = ("observations", "actions", "next_observations", "next_actions", "rewards", "terminals")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch, tmp_path):
    """Tests never download: the URL attempt fails at once, and the cache dir is a tmp dir."""
    monkeypatch.setattr(od, "_download", lambda url, dest, timeout=5.0: "network disabled (test)")
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))


# ----- registry -----
def paper_ids():
    mujoco = [
        f"{e}-{s}-v2"
        for e in ("hopper", "halfcheetah", "walker2d")
        for s in ("medium", "medium-replay", "medium-expert")
    ]
    adroit = [
        f"{e}-{s}-v1" for e in ("pen", "door", "hammer", "relocate") for s in ("human", "cloned")
    ]
    maze = (
        "umaze",
        "umaze-diverse",
        "medium-play",
        "medium-diverse",
        "large-play",
        "large-diverse",
    )
    return mujoco + adroit + [f"antmaze-{m}-v2" for m in maze]


def test_registry_knows_the_23_paper_datasets():
    ids = paper_ids()
    assert len(ids) == 23
    for name in ids:
        info = od.dataset_info(name)
        assert info.name == name and info.url.endswith("/" + info.filename)
        assert info.url.startswith("http://rail.eecs.berkeley.edu/datasets/offline_rl/")
    hmr = od.dataset_info("hopper-medium-replay-v2")
    assert hmr.filename == "hopper_medium_replay-v2.hdf5" and hmr.env_name == "Hopper-v5"
    assert (hmr.obs_dim, hmr.act_dim, hmr.max_episode_steps) == (11, 3, 1000)
    assert (hmr.ref_min, hmr.ref_max) == (-20.272305, 3234.3)
    pen = od.dataset_info("pen-human-v1")
    assert pen.url.endswith("hand_dapg_v1/pen-human-v1.hdf5") and pen.max_episode_steps == 100
    assert (pen.env_name, pen.obs_dim, pen.act_dim) == ("AdroitHandPen-v1", 45, 24)
    am = od.dataset_info("antmaze-medium-play-v2")
    assert (
        am.filename == "Ant_maze_big-maze_noisy_multistart_True_multigoal_False_sparse_fixed.hdf5"
    )
    assert (am.domain, am.obs_dim, am.act_dim, am.ref_min, am.ref_max) == ("antmaze", 29, 8, 0, 1)
    assert od.dataset_info("antmaze-umaze-v2").max_episode_steps == 700
    assert od.dataset_info("hopper-medium") == od.dataset_info("hopper-medium-v2")  # alias


def test_registry_local_and_minari_ids_and_unknown():
    loc = od.dataset_info("walker2d-medium-replay-local")
    assert (loc.filename, loc.url, loc.env_name) == (
        "walker2d-medium-replay-local.hdf5",
        None,
        "Walker2d-v5",
    )
    assert loc.ref_max == od.dataset_info("walker2d-medium-v2").ref_max
    assert od.dataset_info("D4RL/antmaze/umaze-v1").env_name == "AntMaze_UMaze-v4"
    assert od.dataset_info("D4RL/door/cloned-v2").env_name == "AdroitHandDoor-v1"
    assert od.dataset_info("mujoco/hopper/medium-v0").minari_id == "mujoco/hopper/medium-v0"
    with pytest.raises(ValueError, match="unknown dataset id 'hopper-mediun-v2'.*hopper-medium-v2"):
        od.dataset_info("hopper-mediun-v2")


def test_normalized_score():
    info = od.dataset_info("hopper-medium-v2")
    assert od.normalized_score(info, info.ref_max) == pytest.approx(100.0)
    assert od.normalized_score(info, info.ref_min) == pytest.approx(0.0)


# ----- D4RL HDF5 loading -----
def _check_equal(d, expected):
    for k in KEYS:
        assert d[k].dtype == np.float32, k
        np.testing.assert_array_equal(d[k], expected[k], err_msg=k)
    assert d["traj_bounds"].dtype == np.int64
    np.testing.assert_array_equal(d["traj_bounds"], expected["traj_bounds"])


def test_tiny_d4rl_exact_transitions_and_bounds(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "tiny.hdf5")
    d = od.load_dataset("hopper-medium-v2", path=str(tmp_path / "tiny.hdf5"))
    # 15 rows: 2 timeout transitions and the last sample dropped; ep 1 keeps its terminal.
    assert exp["n_transitions"] == 12 and len(d["rewards"]) == 12
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 7, 11, 12])
    np.testing.assert_array_equal(np.flatnonzero(d["terminals"]), [6])
    _check_equal(d, exp)
    raw = exp["raw"]  # next_observations are observations[i + 1] (d4rl), not the file's own:
    np.testing.assert_array_equal(d["next_observations"][6], raw["observations"][8])
    assert not np.array_equal(raw["next_observations"][7], raw["observations"][8])


def test_file_in_dataset_dir_and_no_timeouts_key(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "d4rl.hdf5")
    (tmp_path / "d4rl").mkdir()
    os.replace(tmp_path / "d4rl.hdf5", tmp_path / "d4rl" / "hopper_medium-v2.hdf5")
    _check_equal(od.load_dataset("hopper-medium-v2"), exp)
    # Without a `timeouts` key, d4rl counts steps: a final step at the horizon (5 here), but after
    # the terminal of episode 1 its count restarts at 1, so episode 2 "times out" one row early.
    raw = {k: v for k, v in exp["raw"].items() if k != "timeouts"}
    d = od.qlearning_dataset(raw, "mujoco", horizon=5)
    _check_equal(d, reference_qlearning(raw, horizon=5))
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 7, 10, 12])


@pytest.mark.parametrize("seed", range(5))
def test_vectorised_matches_row_by_row_reference(seed):
    rng = np.random.default_rng(seed)
    n = 300
    raw = {
        "observations": np.cumsum(rng.normal(size=(n, 3)), axis=0).astype(np.float32),
        "actions": rng.normal(size=(n, 2)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": rng.uniform(size=n) < 0.03,
        "timeouts": rng.uniform(size=n) < 0.05,
    }
    for data in (raw, {k: v for k, v in raw.items() if k != "timeouts"}):
        exp = reference_qlearning(data, horizon=7)
        _check_equal(od.qlearning_dataset(data, "mujoco", horizon=7), exp)


def test_antmaze_goal_change_split(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "maze.hdf5", antmaze=True)
    d = od.load_dataset("antmaze-umaze-v2", path=str(tmp_path / "maze.hdf5"))
    # Goal changes after rows 4, 7, 12: those transitions are skipped, the episodes split there.
    assert len(d["rewards"]) == exp["n_transitions"] == 11
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 6, 10, 11])
    np.testing.assert_array_equal(d["terminals"], np.eye(11)[5])  # the real terminal is kept
    _check_equal(d, exp)
    # timeouts are all False and the ant is not reset, so without the fix they would merge.
    plain = od.qlearning_dataset(exp["raw"], "mujoco", horizon=1000)
    assert len(plain["traj_bounds"]) - 1 == 2


# ----- clear errors -----
def test_missing_file_message(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError) as e:
        od.load_dataset("hopper-medium-replay-v2")
    msg = str(e.value)
    for part in (
        "hopper_medium_replay-v2.hdf5",
        str(tmp_path / "d4rl"),
        "gym_mujoco_v2/hopper_medium_replay-v2.hdf5",
        "network disabled (test)",
        "python make_dataset.py --env hopper-medium-replay-local",
        "--dataset PATH",
    ):
        assert part in msg, part
    with pytest.raises(FileNotFoundError, match="no such file"):
        od.load_dataset("hopper-medium-v2", path=str(tmp_path / "nope.hdf5"))


@pytest.mark.slow
def test_a_local_id_without_its_policy_says_it_cannot_be_built(tmp_path, monkeypatch):
    """A local id is built if its policy is shipped: here none is (make_dataset.py runs)."""
    no_policies = [*od.build_command("walker2d-expert-local", tmp_path / "w.hdf5")]
    no_policies += ["--policy-dir", str(tmp_path / "none")]
    monkeypatch.setattr(od, "build_command", lambda name, out: no_policies)
    with pytest.raises(FileNotFoundError, match="cannot be built here: .* train and export a"):
        od.load_dataset("walker2d-expert-local")


def test_download_fallback_is_used_once(tmp_path, monkeypatch):
    src = tmp_path / "src.hdf5"
    exp = write_tiny_d4rl(src)
    calls = []

    def fake_download(url, dest, timeout=5.0):
        calls.append((url, timeout))
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(src.read_bytes())

    monkeypatch.setattr(od, "_download", fake_download)
    _check_equal(od.load_dataset("hopper-medium-v2"), exp)
    assert calls == [(od.dataset_info("hopper-medium-v2").url, 5.0)]


def test_real_download_helper_reports_failure(tmp_path):
    # The unpatched helper on a file:// URL (no network): a failure comes back as a reason.
    reason = REAL_DOWNLOAD((tmp_path / "absent").as_uri(), tmp_path / "out.hdf5", timeout=1.0)
    assert reason is not None and not (tmp_path / "out.hdf5").exists()


def test_download_part_file_is_per_process(tmp_path):
    """Two runs downloading one file at once never write (or rename) each other's partial file."""
    (tmp_path / "src.hdf5").write_bytes(b"d4rl bytes")
    other = tmp_path / "out.hdf5.part"  # the partial file of another process (old fixed name)
    other.write_bytes(b"someone else's half")
    assert REAL_DOWNLOAD((tmp_path / "src.hdf5").as_uri(), tmp_path / "out.hdf5") is None
    assert (tmp_path / "out.hdf5").read_bytes() == b"d4rl bytes"
    assert other.read_bytes() == b"someone else's half"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.hdf5", "out.hdf5.part", "src.hdf5"]


def test_missing_keys(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "a.hdf5")
    with h5py.File(tmp_path / "b.hdf5", "w") as f:
        for k, v in exp["raw"].items():
            if k != "actions":
                f.create_dataset(k, data=v)
    with pytest.raises(ValueError, match=r"missing D4RL keys \['actions'\]"):
        od.load_dataset("hopper-medium-v2", path=str(tmp_path / "b.hdf5"))
    with pytest.raises(ValueError, match=r"missing D4RL keys \['infos/goal'\]"):
        od.load_dataset("antmaze-umaze-v2", path=str(write_path(tmp_path, obs_dim=29, act_dim=8)))


def write_path(tmp_path, **kw):
    write_tiny_d4rl(tmp_path / "w.hdf5", **kw)
    return tmp_path / "w.hdf5"


def test_truncated_and_corrupt_files(tmp_path):
    path = write_path(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        od.load_dataset("hopper-medium-v2", path=str(path))
    path.write_bytes(b"<html>404 Not Found</html>")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        od.load_dataset("hopper-medium-v2", path=str(path))


def test_dimension_mismatch(tmp_path):
    path = write_path(tmp_path)  # obs 11, act 3: a hopper file
    with pytest.raises(ValueError, match="observations have 11 dims but halfcheetah-medium-v2"):
        od.load_dataset("halfcheetah-medium-v2", path=str(path))
    path = write_path(tmp_path, act_dim=4)
    with pytest.raises(ValueError, match=r"actions must be \(15, 3\)"):
        od.load_dataset("hopper-medium-v2", path=str(path))


def test_non_finite_values(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "a.hdf5")
    with h5py.File(tmp_path / "a.hdf5", "r+") as f:
        f["observations"][2, 0] = np.nan
    with pytest.raises(ValueError, match="observations has 1 NaN/inf"):
        od.load_dataset("hopper-medium-v2", path=str(tmp_path / "a.hdf5"))
    assert exp["n_transitions"] == 12


@pytest.mark.parametrize("key", ["terminals", "timeouts"])
def test_nan_flags_are_refused(tmp_path, key):
    """A NaN flag would read as True (an episode end); the loader names the file and the key."""
    path = tmp_path / "a.hdf5"
    exp = write_tiny_d4rl(path)
    flags = exp["raw"][key].astype(np.float32)
    flags[[3, 7]] = [np.nan, np.inf]
    with h5py.File(path, "r+") as f:
        del f[key]
        f[key] = flags
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: {key} has 2 NaN/inf entries"):
        od.load_dataset("hopper-medium-v2", path=str(path))


@pytest.mark.parametrize("key", ["terminals", "timeouts"])
@pytest.mark.parametrize("bad", [0.5, 7.0, -3.0])
def test_flags_other_than_0_or_1_are_refused(tmp_path, key, bad):
    """-3 would read as an episode end, 0.5 and 7 as something a flag is not: refused by name."""
    path = tmp_path / "a.hdf5"
    exp = write_tiny_d4rl(path)
    flags = exp["raw"][key].astype(np.float32)
    flags[4] = bad
    with h5py.File(path, "r+") as f:
        del f[key]
        f[key] = flags
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: {key} must be 0 or 1, got 1"):
        od.load_dataset("hopper-medium-v2", path=str(path))
    flags[4] = 1.0  # exactly 0 and 1, as floats or bools, are flags
    with h5py.File(path, "r+") as f:
        del f[key]
        f[key] = flags
    od.load_dataset("hopper-medium-v2", path=str(path))


def test_a_dataset_folder_is_named_as_a_folder(tmp_path):
    with pytest.raises(ValueError, match=r"is a folder: give the D4RL-format HDF5 file itself"):
        od.load_dataset("hopper-medium-v2", path=str(tmp_path))


@pytest.mark.parametrize("value", [np.float32(1.5), b"not numbers", np.array([b"a", b"b"])])
def test_scalar_or_text_observations_are_refused(tmp_path, value):
    path = tmp_path / "a.hdf5"
    write_tiny_d4rl(path)
    with h5py.File(path, "r+") as f:
        del f["observations"]
        f["observations"] = value
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: observations must be"):
        od.load_dataset("hopper-medium-v2", path=str(path))


# ----- Minari -----
@pytest.mark.filterwarnings("ignore::UserWarning")  # minari's metadata advice for a test dataset
def test_minari_local_store(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    try:
        from minari.data_collector.episode_buffer import EpisodeBuffer
    except ImportError:
        pytest.skip("this minari has no EpisodeBuffer")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rng = np.random.default_rng(0)
    box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)  # noqa: E731

    def buffers(dict_obs, specs, obs_dim, act_dim):
        out = []
        for i, (length, term) in enumerate(specs):
            if dict_obs:
                obs = {
                    "achieved_goal": rng.normal(size=(length + 1, 2)),
                    "desired_goal": np.tile(rng.normal(size=2), (length + 1, 1)),
                    "observation": rng.normal(size=(length + 1, 27)),
                }
            else:
                obs = rng.normal(size=(length + 1, obs_dim))
            out.append(
                EpisodeBuffer(
                    id=i,
                    observations=obs,
                    actions=rng.uniform(-1, 1, (length, act_dim)).astype(np.float32),
                    rewards=rng.normal(size=length),
                    terminations=np.r_[np.zeros(length - 1, bool), term],
                    truncations=np.r_[np.zeros(length - 1, bool), not term],
                    infos={},
                )
            )
        return out

    meta = dict(algorithm_name="test", author="t", author_email="t@t", code_permalink="t")
    specs = [(5, False), (3, True), (4, False)]
    try:
        minari.create_dataset_from_buffers(
            "mujoco/hopper/medium-v0",
            buffers(False, specs, 11, 3),
            observation_space=box(11),
            action_space=gym.spaces.Box(-1, 1, (3,), np.float32),
            **meta,
        )
        minari.create_dataset_from_buffers(
            "D4RL/antmaze/umaze-v1",
            buffers(True, specs, 29, 8),
            observation_space=gym.spaces.Dict(
                {"achieved_goal": box(2), "desired_goal": box(2), "observation": box(27)}
            ),
            action_space=gym.spaces.Box(-1, 1, (8,), np.float32),
            **meta,
        )
    except Exception as e:  # noqa: BLE001
        pytest.skip(f"cannot build a local Minari dataset here: {e}")

    d = od.load_dataset("mujoco/hopper/medium-v0")
    # Truncated episodes lose their last step (d4rl timeout rule), terminal ones keep it.
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 7, 10])
    np.testing.assert_array_equal(np.flatnonzero(d["terminals"]), [6])
    ep0 = next(minari.load_dataset("mujoco/hopper/medium-v0").iterate_episodes())
    np.testing.assert_allclose(d["next_observations"][:4], ep0.observations[1:5], rtol=1e-6)
    np.testing.assert_allclose(d["next_actions"][:3], ep0.actions[1:4])
    maze = od.load_dataset("D4RL/antmaze/umaze-v1")
    assert maze["observations"].shape == (10, 29)
    ep0 = next(minari.load_dataset("D4RL/antmaze/umaze-v1").iterate_episodes())
    np.testing.assert_allclose(maze["observations"][0, :2], ep0.observations["achieved_goal"][0])
    np.testing.assert_allclose(maze["observations"][0, 2:], ep0.observations["observation"][0])
    # Minari reference scores, when the dataset has them, replace D4RL's.
    meta_file = tmp_path / "minari" / "mujoco" / "hopper" / "medium-v0" / "data" / "metadata.json"
    m = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**m, "ref_min_score": -5.0, "ref_max_score": 3000.0}))
    info = od.dataset_info("mujoco/hopper/medium-v0")
    assert (info.ref_min, info.ref_max) == (-5.0, 3000.0)
    with pytest.raises(FileNotFoundError, match="not in the local Minari store"):
        od.load_dataset("D4RL/pen/human-v2")


# ----- evaluation env -----
def test_make_env_checks_obs_dim():
    pytest.importorskip("mujoco")
    info = od.dataset_info("hopper-medium-replay-local")
    env = od.make_env(info, seed=0)
    assert env.observation_space.shape == (11,)
    env.close()
    import dataclasses

    with pytest.raises(ValueError, match="observations have shape"):
        od.make_env(dataclasses.replace(info, obs_dim=12))


@pytest.mark.slow
def test_missing_local_dataset_is_built_on_the_spot(tmp_path, capsys):
    data = od.load_dataset("hopper-medium-replay-local")
    assert "building it now with make_dataset.py" in capsys.readouterr().out
    assert (tmp_path / "d4rl" / "hopper-medium-replay-local.hdf5").exists()
    assert len(data["rewards"]) > 100_000 and data["traj_bounds"][-1] == len(data["rewards"])
    od.load_dataset("hopper-medium-replay-local")  # now from the file, without building
    assert "building" not in capsys.readouterr().out
    import make_dataset  # the same data as make_dataset.py's own build

    direct = make_dataset.build(
        make_dataset.BuildArgs(env="hopper-medium-replay-local", out=str(tmp_path / "m.hdf5"))
    )
    same = od.load_dataset("hopper-medium-replay-local", path=str(direct))
    assert od.dataset_hash(same) == od.dataset_hash(data)


def module_imports(module: str) -> set[str]:
    """Every module name `module`.py imports, at module level or inside any function."""
    tree = ast.parse((ROOT / f"{module}.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_data_modules_form_layers():
    """labelers (otirl_min) -> data (offline_data) -> builder (make_dataset), and the run
    bookkeeping knows none of the project: no import circle, not even a deferred one."""
    ours = {"otirl_min", "offline_data", "make_dataset", "bookkeeping"}
    below = {m: module_imports(m) & ours for m in ours}
    assert below == {"otirl_min": set(), "offline_data": {"otirl_min"}, "bookkeeping": set(),
                     "make_dataset": {"offline_data", "bookkeeping"}}  # fmt: skip
    project = {p.stem for p in ROOT.glob("*.py")}
    assert module_imports("bookkeeping") & project == set()


def test_the_tree_has_no_import_circle():
    """Every module of the project imports only downward (deferred imports included): the graph of
    its imports has no cycle (rebrac.py no longer imports rebrac_grid.py, its driver)."""
    ours = {p.stem for p in ROOT.glob("*.py")}
    graph = {m: module_imports(m) & ours - {m} for m in ours}
    done, path = set(), []

    def visit(m):
        assert m not in path, f"import circle: {' -> '.join([*path[path.index(m) :], m])}"
        if m in done:
            return
        path.append(m)
        for n in sorted(graph[m]):
            visit(n)
        path.pop()
        done.add(m)

    for m in sorted(ours):
        visit(m)


def test_dataset_hash_sees_any_change():
    rng = np.random.default_rng(0)
    d = {"observations": rng.normal(size=(5, 3)), "rewards": np.ones(5, np.float32)}
    h = od.dataset_hash(d)
    assert h == od.dataset_hash({k: v.copy() for k, v in d.items()})
    d["rewards"][3] = 1.5
    assert od.dataset_hash(d) != h
    assert od.dataset_hash({"rewards": np.ones(5, np.float64)}) != od.dataset_hash(
        {"rewards": np.ones(5, np.float32)}
    )


def test_pack_buffer_rows_and_split_batch():
    """Hand-computed rows: normalized states, mask = 1 - terminal, the labels' rewards, extras."""
    obs = np.array([[1.0, 2.0], [3.0, 2.0], [5.0, 8.0]], np.float32)
    data = {"observations": obs, "next_observations": obs[::-1].copy(),
            "actions": np.array([[0.5], [-0.5], [0.25]], np.float32),
            "terminals": np.array([0.0, 1.0, 0.0], np.float32),
            "next_actions": np.array([[0.1], [0.2], [0.3]], np.float32)}  # fmt: skip
    rewards = torch.tensor([1.0, 2.0, 3.0])
    buffer = od.pack_buffer(data, rewards, None, True, "cpu", extra=(data["next_actions"],))
    mean, std = np.array([3.0, 4.0]), np.array([np.sqrt(8 / 3), np.sqrt(8.0)]) + 1e-3
    obs_t, act, reward, mask, next_obs, next_act = od.split_batch(buffer.rows, 2, 1)
    torch.testing.assert_close(obs_t, torch.tensor((obs - mean) / std, dtype=torch.float32))
    torch.testing.assert_close(
        next_obs, torch.tensor((obs[::-1] - mean) / std, dtype=torch.float32)
    )
    assert act.flatten().tolist() == [0.5, -0.5, 0.25] and reward.tolist() == [1.0, 2.0, 3.0]
    assert mask.tolist() == [1.0, 0.0, 1.0] and next_act.flatten().tolist() == pytest.approx(
        [0.1, 0.2, 0.3]
    )
    plain = od.pack_buffer(data, rewards, None, False, "cpu")
    assert plain.rows.shape == (3, 2 + 1 + 1 + 1 + 2) and len(od.split_batch(plain.rows, 2, 1)) == 5
    assert plain.obs_mean.tolist() == [0.0, 0.0] and plain.obs_std.tolist() == [1.0, 1.0]
    stacked = od.split_batch(plain.rows.expand(4, 3, 7), 2, 1)  # (S, B, row) of stacked seeds
    assert stacked[0].shape == (4, 3, 2) and stacked[2].shape == (4, 3)
