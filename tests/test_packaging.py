"""The installed package: pyproject.toml's py-modules lists every module at the root, and the wheel
installed in a fresh venv, outside the checkout, imports each of them and relabels a tiny dataset.
Nothing is downloaded: the wheel is built without build isolation, installed with --no-index
--no-deps, and the fresh venv sees this venv's packages (torch included) through a .pth file."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(p.stem for p in ROOT.glob("*.py"))  # every top-level module of the project


def test_py_modules_lists_every_module_at_the_root():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert sorted(config["py-modules"]) == MODULES
    assert set(config) == {"py-modules"}  # no packages or data lists to fall out of date


def run(*cmd, **kwargs) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert res.returncode == 0, f"{cmd}: {res.stdout[-2000:]}{res.stderr[-2000:]}"
    return res


IMPORT_ALL = textwrap.dedent(
    """
    import importlib, json, sys
    import numpy as np
    files = {m: importlib.import_module(m).__file__ for m in sys.argv[1:]}
    import otirl_min
    obs = np.array([[1, 0], [0, 1], [1, 1], [1, 1]], dtype=np.float32)
    data = {"observations": obs, "rewards": np.array([1.0, 1.0, 0.0, 0.0], dtype=np.float32),
            "traj_bounds": np.array([0, 2, 4])}
    r, stats = otirl_min.relabel(data, "ot", "mujoco", verbose=False)
    print(json.dumps({"files": files, "rewards": r.tolist(), "experts": stats["expert_indices"]}))
    """
)


@pytest.mark.slow
def test_the_wheel_installs_and_imports_every_module_outside_the_checkout(tmp_path):
    """Build the wheel from a copy of what it packages (the root's *.py, pyproject.toml and the
    README: no build/ or egg-info left in the checkout), install it in a fresh venv and, from a
    folder outside the checkout, import every module from that venv and relabel two trajectories."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ["pyproject.toml", "README.md"] + [f"{m}.py" for m in MODULES]:
        shutil.copy2(ROOT / name, src / name)
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    run(*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", str(src), "-w", wheels)
    (wheel,) = wheels.glob("otirl_min-*.whl")

    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", str(venv))
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env |= {"PYTHONNOUSERSITE": "1", "PIP_NO_INDEX": "1", "PIP_CONFIG_FILE": os.devnull}
    run(*pip, "--python", str(python), "install", "--no-deps", "--no-index", str(wheel), env=env)
    purelib = run(
        str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))", env=env
    ).stdout.strip()
    # This venv's packages, read-only, after the fresh venv's own: a plain path line, so their
    # .pth files (this venv's editable install of the project among them) are not run.
    (Path(purelib) / "shared.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    res = run(str(python), "-c", IMPORT_ALL, *MODULES, cwd=outside, env=env)
    found = json.loads(res.stdout.splitlines()[-1])
    assert sorted(found["files"]) == MODULES
    for module, file in found["files"].items():
        assert Path(file).resolve().parent == Path(purelib).resolve(), (module, file)
    # OT: the expert against itself scores highest, the other trajectory less (test_relabel.py).
    rewards = found["rewards"]
    assert found["experts"] == [0] and len(rewards) == 4 and sum(rewards[:2]) > sum(rewards[2:])
