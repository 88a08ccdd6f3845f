"""Temporary names and the sweep of temporaries left by killed processes (torchsph.trajectory.atomic)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchsph.trajectory import atomic
from torchsph.trajectory.atomic import (building, remove_dead_temporaries, remove_dead_temporaries_in,
                                temporary_sibling)


@pytest.fixture
def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _touch(directory: Path, name: str) -> Path:
    path = directory / name
    path.write_bytes(b"partial")
    return path


def test_temporary_name_carries_host_and_pid(tmp_path):
    name = temporary_sibling(tmp_path / "train.h5").name
    assert name == f".train.h5.tmp-{atomic._host()}-{os.getpid()}"
    assert "/" not in atomic._host() and atomic._host()


def test_host_name_is_made_safe_for_file_names(monkeypatch):
    monkeypatch.setattr(atomic.socket, "gethostname", lambda: "node-7/a b")
    assert atomic._host() == "node_7_a_b"  # '-' would make the pid ambiguous


def test_only_this_machines_dead_temporaries_are_removed(tmp_path, dead_pid):
    host = atomic._host()
    target = tmp_path / "train.h5"
    dead_here = _touch(tmp_path, f".train.h5.tmp-{host}-{dead_pid}")
    legacy_dead = _touch(tmp_path, f".train.h5.tmp-{dead_pid}")  # written by an older version
    live_here = _touch(tmp_path, f".train.h5.tmp-{host}-{os.getppid()}")
    mine = _touch(tmp_path, f".train.h5.tmp-{host}-{os.getpid()}")
    # Another node of a multi-node run, on a shared filesystem: its pid means nothing here.
    other_node = _touch(tmp_path, f".train.h5.tmp-{host}x-{dead_pid}")
    other_target = _touch(tmp_path, f".valid.h5.tmp-{host}-{dead_pid}")
    remove_dead_temporaries(target)
    assert not dead_here.exists() and not legacy_dead.exists()
    assert live_here.exists() and mine.exists() and other_node.exists() and other_target.exists()


def test_directory_sweep_covers_every_target_but_not_subdirectories(tmp_path, dead_pid):
    host = atomic._host()
    stale = [_touch(tmp_path, f".{name}.tmp-{host}-{dead_pid}") for name in ("train.h5", "metadata.json")]
    (tmp_path / "sub").mkdir()
    nested = _touch(tmp_path / "sub", f".test.h5.tmp-{host}-{dead_pid}")
    finished = _touch(tmp_path, "train.h5")
    remove_dead_temporaries_in(tmp_path)
    assert not any(p.exists() for p in stale)
    assert nested.exists() and finished.exists()


def test_building_commits_on_success_and_removes_its_temporary_on_error(tmp_path):
    target = tmp_path / "table.md"
    with building(target) as temporary:
        temporary.write_text("done")
    assert target.read_text() == "done"
    with pytest.raises(RuntimeError):
        with building(target) as temporary:
            temporary.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "done" and not temporary.exists()
