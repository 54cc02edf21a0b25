"""label_check.py: its output path is checked before any work."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import label_check

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("where", ["missing/x.json", "FILE/x.json", "."])
def test_an_unwritable_json_path_is_refused_before_any_work(where, tmp_path, monkeypatch):
    (tmp_path / "FILE").write_text("")
    checked = []
    monkeypatch.setattr(label_check, "check", lambda run, demo_dir: checked.append(run) or {})
    monkeypatch.setattr(label_check, "markdown", lambda result: "")
    json_path = tmp_path / where
    with pytest.raises(label_check.CheckError, match=r"--json .*(does not exist|is a f)"):
        label_check.main(["--run", str(tmp_path / "run"), "--json", str(json_path)])
    assert checked == []  # no run was read


@pytest.mark.slow
def test_the_command_line_says_it_in_one_line(tmp_path):
    out = tmp_path / "missing" / "x.json"
    cmd = [sys.executable, str(ROOT / "label_check.py"), "--run", str(tmp_path), "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip() == (
        f"label_check.py: error: --json {out}: its folder {out.parent} does not exist; create the "
        "folder or give another --json"
    )
