"""Offline data path (otirl_min sections 6-7): D4RL/Minari loading and the relabeling pipeline."""

import json
import math
import os

import h5py
import numpy as np
import pytest
from d4rl_fixtures import reference_qlearning, write_tiny_d4rl

import otirl_min as om

REAL_DOWNLOAD = om._download
KEYS = ("observations", "actions", "next_observations", "next_actions", "rewards", "terminals")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch, tmp_path):
    """Tests never download: the URL attempt fails at once, and the cache dir is a tmp dir."""
    monkeypatch.setattr(om, "_download", lambda url, dest, timeout=5.0: "network disabled (test)")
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
        info = om.dataset_info(name)
        assert info.name == name and info.url.endswith("/" + info.filename)
        assert info.url.startswith("http://rail.eecs.berkeley.edu/datasets/offline_rl/")
    hmr = om.dataset_info("hopper-medium-replay-v2")
    assert hmr.filename == "hopper_medium_replay-v2.hdf5" and hmr.env_name == "Hopper-v5"
    assert (hmr.obs_dim, hmr.act_dim, hmr.max_episode_steps) == (11, 3, 1000)
    assert (hmr.ref_min, hmr.ref_max) == (-20.272305, 3234.3)
    pen = om.dataset_info("pen-human-v1")
    assert pen.url.endswith("hand_dapg_v1/pen-human-v1.hdf5") and pen.max_episode_steps == 100
    assert (pen.env_name, pen.obs_dim, pen.act_dim) == ("AdroitHandPen-v1", 45, 24)
    am = om.dataset_info("antmaze-medium-play-v2")
    assert (
        am.filename == "Ant_maze_big-maze_noisy_multistart_True_multigoal_False_sparse_fixed.hdf5"
    )
    assert (am.domain, am.obs_dim, am.act_dim, am.ref_min, am.ref_max) == ("antmaze", 29, 8, 0, 1)
    assert om.dataset_info("antmaze-umaze-v2").max_episode_steps == 700
    assert om.dataset_info("hopper-medium") == om.dataset_info("hopper-medium-v2")  # alias


def test_registry_local_and_minari_ids_and_unknown():
    loc = om.dataset_info("walker2d-medium-replay-local")
    assert (loc.filename, loc.url, loc.env_name) == (
        "walker2d-medium-replay-local.hdf5",
        None,
        "Walker2d-v5",
    )
    assert loc.ref_max == om.dataset_info("walker2d-medium-v2").ref_max
    assert om.dataset_info("D4RL/antmaze/umaze-v1").env_name == "AntMaze_UMaze-v4"
    assert om.dataset_info("D4RL/door/cloned-v2").env_name == "AdroitHandDoor-v1"
    assert om.dataset_info("mujoco/hopper/medium-v0").minari_id == "mujoco/hopper/medium-v0"
    with pytest.raises(ValueError, match="unknown dataset id 'hopper-mediun-v2'.*hopper-medium-v2"):
        om.dataset_info("hopper-mediun-v2")


def test_normalized_score():
    info = om.dataset_info("hopper-medium-v2")
    assert om.normalized_score(info, info.ref_max) == pytest.approx(100.0)
    assert om.normalized_score(info, info.ref_min) == pytest.approx(0.0)


# ----- D4RL HDF5 loading -----
def _check_equal(d, expected):
    for k in KEYS:
        assert d[k].dtype == np.float32, k
        np.testing.assert_array_equal(d[k], expected[k], err_msg=k)
    assert d["traj_bounds"].dtype == np.int64
    np.testing.assert_array_equal(d["traj_bounds"], expected["traj_bounds"])


def test_tiny_d4rl_exact_transitions_and_bounds(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "tiny.hdf5")
    d = om.load_dataset("hopper-medium-v2", path=str(tmp_path / "tiny.hdf5"))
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
    _check_equal(om.load_dataset("hopper-medium-v2"), exp)
    # Without a `timeouts` key, d4rl counts steps: a final step at the horizon (5 here), but after
    # the terminal of episode 1 its count restarts at 1, so episode 2 "times out" one row early.
    raw = {k: v for k, v in exp["raw"].items() if k != "timeouts"}
    d = om.qlearning_dataset(raw, "mujoco", horizon=5)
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
        _check_equal(om.qlearning_dataset(data, "mujoco", horizon=7), exp)


def test_antmaze_goal_change_split(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "maze.hdf5", antmaze=True)
    d = om.load_dataset("antmaze-umaze-v2", path=str(tmp_path / "maze.hdf5"))
    # Goal changes after rows 4, 7, 12: those transitions are skipped, the episodes split there.
    assert len(d["rewards"]) == exp["n_transitions"] == 11
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 6, 10, 11])
    np.testing.assert_array_equal(d["terminals"], np.eye(11)[5])  # the real terminal is kept
    _check_equal(d, exp)
    # timeouts are all False and the ant is not reset, so without the fix they would merge.
    plain = om.qlearning_dataset(exp["raw"], "mujoco", horizon=1000)
    assert len(plain["traj_bounds"]) - 1 == 2


# ----- clear errors -----
def test_missing_file_message(tmp_path):
    with pytest.raises(FileNotFoundError) as e:
        om.load_dataset("hopper-medium-replay-v2")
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
    with pytest.raises(FileNotFoundError, match="make_dataset.py --env walker2d-expert-local"):
        om.load_dataset("walker2d-expert-local")
    with pytest.raises(FileNotFoundError, match="no such file"):
        om.load_dataset("hopper-medium-v2", path=str(tmp_path / "nope.hdf5"))


def test_download_fallback_is_used_once(tmp_path, monkeypatch):
    src = tmp_path / "src.hdf5"
    exp = write_tiny_d4rl(src)
    calls = []

    def fake_download(url, dest, timeout=5.0):
        calls.append((url, timeout))
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(src.read_bytes())

    monkeypatch.setattr(om, "_download", fake_download)
    _check_equal(om.load_dataset("hopper-medium-v2"), exp)
    assert calls == [(om.dataset_info("hopper-medium-v2").url, 5.0)]


def test_real_download_helper_reports_failure(tmp_path):
    # The unpatched helper on a file:// URL (no network): a failure comes back as a reason.
    reason = REAL_DOWNLOAD((tmp_path / "absent").as_uri(), tmp_path / "out.hdf5", timeout=1.0)
    assert reason is not None and not (tmp_path / "out.hdf5").exists()


def test_missing_keys(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "a.hdf5")
    with h5py.File(tmp_path / "b.hdf5", "w") as f:
        for k, v in exp["raw"].items():
            if k != "actions":
                f.create_dataset(k, data=v)
    with pytest.raises(ValueError, match=r"missing D4RL keys \['actions'\]"):
        om.load_dataset("hopper-medium-v2", path=str(tmp_path / "b.hdf5"))
    with pytest.raises(ValueError, match=r"missing D4RL keys \['infos/goal'\]"):
        om.load_dataset("antmaze-umaze-v2", path=str(write_path(tmp_path, obs_dim=29, act_dim=8)))


def write_path(tmp_path, **kw):
    write_tiny_d4rl(tmp_path / "w.hdf5", **kw)
    return tmp_path / "w.hdf5"


def test_truncated_and_corrupt_files(tmp_path):
    path = write_path(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        om.load_dataset("hopper-medium-v2", path=str(path))
    path.write_bytes(b"<html>404 Not Found</html>")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        om.load_dataset("hopper-medium-v2", path=str(path))


def test_dimension_mismatch(tmp_path):
    path = write_path(tmp_path)  # obs 11, act 3: a hopper file
    with pytest.raises(ValueError, match="observations have 11 dims but halfcheetah-medium-v2"):
        om.load_dataset("halfcheetah-medium-v2", path=str(path))
    path = write_path(tmp_path, act_dim=4)
    with pytest.raises(ValueError, match=r"actions must be \(15, 3\)"):
        om.load_dataset("hopper-medium-v2", path=str(path))


def test_non_finite_values(tmp_path):
    exp = write_tiny_d4rl(tmp_path / "a.hdf5")
    with h5py.File(tmp_path / "a.hdf5", "r+") as f:
        f["observations"][2, 0] = np.nan
    with pytest.raises(ValueError, match="observations has 1 NaN/inf"):
        om.load_dataset("hopper-medium-v2", path=str(tmp_path / "a.hdf5"))
    assert exp["n_transitions"] == 12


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

    d = om.load_dataset("mujoco/hopper/medium-v0")
    # Truncated episodes lose their last step (d4rl timeout rule), terminal ones keep it.
    np.testing.assert_array_equal(d["traj_bounds"], [0, 4, 7, 10])
    np.testing.assert_array_equal(np.flatnonzero(d["terminals"]), [6])
    ep0 = next(minari.load_dataset("mujoco/hopper/medium-v0").iterate_episodes())
    np.testing.assert_allclose(d["next_observations"][:4], ep0.observations[1:5], rtol=1e-6)
    np.testing.assert_allclose(d["next_actions"][:3], ep0.actions[1:4])
    maze = om.load_dataset("D4RL/antmaze/umaze-v1")
    assert maze["observations"].shape == (10, 29)
    ep0 = next(minari.load_dataset("D4RL/antmaze/umaze-v1").iterate_episodes())
    np.testing.assert_allclose(maze["observations"][0, :2], ep0.observations["achieved_goal"][0])
    np.testing.assert_allclose(maze["observations"][0, 2:], ep0.observations["observation"][0])
    # Minari reference scores, when the dataset has them, replace D4RL's.
    meta_file = tmp_path / "minari" / "mujoco" / "hopper" / "medium-v0" / "data" / "metadata.json"
    m = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**m, "ref_min_score": -5.0, "ref_max_score": 3000.0}))
    info = om.dataset_info("mujoco/hopper/medium-v0")
    assert (info.ref_min, info.ref_max) == (-5.0, 3000.0)
    with pytest.raises(FileNotFoundError, match="not in the local Minari store"):
        om.load_dataset("D4RL/pen/human-v2")


# ----- evaluation env -----
def test_make_env_checks_obs_dim():
    pytest.importorskip("mujoco")
    info = om.dataset_info("hopper-medium-replay-local")
    env = om.make_env(info, seed=0)
    assert env.observation_space.shape == (11,)
    env.close()
    import dataclasses

    with pytest.raises(ValueError, match="observations have shape"):
        om.make_env(dataclasses.replace(info, obs_dim=12))


# ----- relabeling pipeline -----
def tiny_dataset():
    """Two 2-step trajectories in 2-d: the expert e = (x, y) (true return 2) and one other."""
    obs = np.array([[1, 0], [0, 1], [1, 1], [1, 1]], dtype=np.float32)
    return {
        "observations": obs,
        "rewards": np.array([1.0, 1.0, 0.0, 0.0], dtype=np.float32),
        "traj_bounds": np.array([0, 2, 4]),
    }


C = 1 - 1 / math.sqrt(2)  # cosine distance between (1, 1) and (1, 0) or (0, 1)


@pytest.mark.parametrize("reward", ["ot", "temporalOT"])
def test_relabel_ot_squash_and_scale_by_hand(reward):
    # The expert against itself: plan = diag(1/2), r = 0 -> 5 exp(0) = 5 per step, return 10.
    # (1, 1) is at distance C of both expert states: plan uniform 1/4, r_i = -C/2, T r_i = -C,
    # squashed 5 exp(5 T r / S) = 5 exp(-2.5 C) with S = 2; scale = 1000 / (10 - 10 exp(-2.5 C)).
    # TemporalOT (k_c = 3, clamped at the end): its context cost is C too; the band covers all.
    info = om.dataset_info("hopper-medium-v2")
    r, stats = om.relabel(tiny_dataset(), reward, info, verbose=False)
    other = 5 * math.exp(-2.5 * C)
    scale = 1000 / (10 - 2 * other)
    np.testing.assert_allclose(r, np.array([5, 5, other, other]) * scale, rtol=1e-5)
    assert stats["scale"] == pytest.approx(scale) and stats["bias"] == 0
    assert stats["expert_indices"] == [0] and stats["expert_lengths"] == [2]
    assert stats["expert_returns"] == [2.0] and stats["spearman"] == pytest.approx(1.0)
    # AntMaze: beta = 1 without /S -> 5 exp(-C); bias -2.
    r, stats = om.relabel(
        tiny_dataset(), reward, om.dataset_info("antmaze-umaze-v2"), verbose=False
    )
    other = 5 * math.exp(-C)
    scale = 1000 / (10 - 2 * other)
    np.testing.assert_allclose(r, np.array([5, 5, other, other]) * scale - 2, rtol=1e-5)


@pytest.mark.parametrize("reward", ["segMatch", "minDist"])
def test_relabel_exp_squash_by_hand(reward):
    # exp(r): the expert gets exp(0) = 1 per step; (1, 1) gets exp(-C) with either labeler.
    d = tiny_dataset()
    r, stats = om.relabel(d, reward, om.dataset_info("hopper-medium-v2"), verbose=False)
    scale = 1000 / (2 - 2 * math.exp(-C))
    np.testing.assert_allclose(r, np.array([1, 1, math.exp(-C), math.exp(-C)]) * scale, rtol=1e-5)
    assert r.dtype == np.float32 and stats["labeling_seconds"] >= 0
    # Reversed expert states: Seg-match sees distance 1 per step, Min-Dist sees 0.
    d["observations"] = np.array([[1, 0], [0, 1], [0, 1], [1, 0]], dtype=np.float32)
    d["rewards"] = np.array([1.0, 1.0, 0.0, 0.1], dtype=np.float32)
    r, _ = om.relabel(d, reward, om.dataset_info("hopper-medium-v2"), verbose=False)
    if reward == "segMatch":
        scale = 1000 / (2 - 2 * math.exp(-1))
        np.testing.assert_allclose(
            r, np.array([1, 1, math.exp(-1), math.exp(-1)]) * scale, rtol=1e-5
        )
    else:
        np.testing.assert_allclose(r, np.ones(4), rtol=1e-6)  # equal returns: scale 1


def test_oracle_scaling():
    d = tiny_dataset()
    d["rewards"] = np.array([3.0, 1.0, 0.5, 0.5], dtype=np.float32)
    r, stats = om.relabel(d, "oracle", om.dataset_info("walker2d-medium-v2"), verbose=False)
    np.testing.assert_allclose(r, d["rewards"] * 1000 / (4 - 1), rtol=1e-6)
    assert stats["spearman"] == pytest.approx(1.0) and stats["expert_indices"] == []
    assert stats["spearman_per_step"] == pytest.approx(1.0)
    r, _ = om.relabel(d, "oracle", om.dataset_info("antmaze-large-play-v2"), verbose=False)
    np.testing.assert_allclose(r, d["rewards"] - 1)  # OTR: AntMaze scale 1, bias -1


def test_select_experts_top_k_and_antmaze_rule():
    # returns 5, 3, 1; first xy at distance 10, 0.1, 1 from the origin.
    obs = np.zeros((6, 29), dtype=np.float32)
    obs[[0, 2, 4], :2] = [[10, 0], [0, 0.1], [1, 0]]
    d = {
        "observations": obs,
        "rewards": np.array([2.5, 2.5, 1.5, 1.5, 0.5, 0.5], dtype=np.float32),
        "traj_bounds": np.array([0, 2, 4, 6]),
    }
    assert om.select_experts(d, om.dataset_info("hopper-medium-v2"), 2).tolist() == [0, 1]
    # AntMaze: return / (1e-4 + |xy|) = 0.5, ~30, ~1 -> trajectory 1, then 2, then 0.
    assert om.select_experts(d, om.dataset_info("antmaze-umaze-v2"), 3).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="n_experts"):
        om.select_experts(d, om.dataset_info("hopper-medium-v2"), 4)


def test_relabel_multi_expert_matches_best_expert_rewards():
    rng = np.random.default_rng(0)
    lengths = [7, 5, 9, 6, 8]
    obs = rng.normal(size=(sum(lengths), 3)).astype(np.float32)
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    d = {"observations": obs, "rewards": rng.uniform(size=len(obs)).astype(np.float32)}
    d["traj_bounds"] = bounds
    info = om.dataset_info("hopper-medium-v2")
    idx = om.select_experts(d, info, 3)
    experts = [obs[bounds[k] : bounds[k + 1]] for k in idx]
    for reward in ("minDist", "segMatch"):  # minDist takes the batched path
        r, stats = om.relabel(d, reward, info, n_experts=3, verbose=False)
        ref = np.concatenate(
            [
                om.best_expert_rewards(obs[lo:hi], experts, om.LABELERS[reward], np.exp)
                for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
            ]
        )
        np.testing.assert_allclose(r, ref * stats["scale"], rtol=1e-5)


def test_relabel_bad_input_and_printout(capsys):
    d = tiny_dataset()
    with pytest.raises(ValueError, match="unknown reward 'OT'"):
        om.relabel(d, "OT", om.dataset_info("hopper-medium-v2"))
    om.relabel(d, "segMatch", om.dataset_info("hopper-medium-v2"))
    out = capsys.readouterr().out
    assert "labeled in" in out and "length 2, true return 2.0" in out and "Spearman rho" in out
    d["traj_bounds"] = np.array([0, 3])
    with pytest.raises(ValueError, match="traj_bounds"):
        om.relabel(d, "segMatch", om.dataset_info("hopper-medium-v2"))
