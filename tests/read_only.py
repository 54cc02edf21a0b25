"""A read-only file system for the tests, which root's chmod cannot make: simulated in-process
(every write under a folder fails with EROFS, as Linux fails it) or, where `unshare -m` and
`mount` work, a real read-only tmpfs around a subprocess."""

from __future__ import annotations

import builtins
import collections
import errno
import functools
import io
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import h5py

WRITE_MODES = set("wax+")


def simulate(monkeypatch, root: Path) -> None:
    """Writes under `root` fail with OSError(EROFS) as on a read-only mount: mkdir of a new folder,
    touch, open for writing, unlink (also of a missing file, as Linux does: the mount is checked
    before the name), rename, h5py.File for writing; disk_usage says nothing is free (a full
    read-only image, which made make_dataset read EROFS as a full disk). Reads work."""
    root = Path(root).resolve()

    def under(path) -> bool:  # a path under root (not a file descriptor or a file object)
        if not isinstance(path, str | bytes | os.PathLike):
            return False
        return Path(os.path.abspath(os.fsdecode(path))).is_relative_to(root)

    def erofs(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))

    def guard(real, check=lambda path, *a, **kw: True):
        @functools.wraps(real)
        def wrapper(path, *a, **kw):
            if under(path) and check(path, *a, **kw):
                erofs(path)
            return real(path, *a, **kw)

        return wrapper

    def writes(path, mode="r", *a, **kw) -> bool:
        return bool(WRITE_MODES & set(mode))

    monkeypatch.setattr(Path, "mkdir", guard(Path.mkdir, lambda p, *a, **kw: not p.is_dir()))
    monkeypatch.setattr(Path, "touch", guard(Path.touch))
    monkeypatch.setattr(Path, "unlink", guard(Path.unlink))
    for module in (builtins, io):
        monkeypatch.setattr(module, "open", guard(builtins.open, writes))
    monkeypatch.setattr(os, "replace", guard(os.replace))
    monkeypatch.setattr(h5py, "File", guard(h5py.File, lambda p, mode="r", *a, **kw: mode != "r"))
    usage = collections.namedtuple("usage", "total used free")
    real_usage = shutil.disk_usage
    monkeypatch.setattr(
        shutil, "disk_usage", lambda p: usage(2**20, 2**20, 0) if under(p) else real_usage(p)
    )


@functools.cache
def can_mount() -> bool:
    """Whether a read-only tmpfs can be mounted in a private mount namespace here."""
    if shutil.which("unshare") is None:
        return False
    with tempfile.TemporaryDirectory() as folder:
        try:
            res = run_on_mount(Path(folder), ["true"], capture_output=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return False
    return res.returncode == 0


def run_on_mount(folder: Path, cmd: list[str], **kw) -> subprocess.CompletedProcess:
    """cmd, run with a read-only tmpfs (1 MiB: less free than bookkeeping.LOW_SPACE) mounted on
    `folder` in its own mount namespace (gone when it exits; nothing outside it sees the mount)."""
    script = 'mount -t tmpfs -o ro,size=1m tmpfs "$1" && shift && exec "$@"'
    return subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", str(folder), *cmd], **kw)
