"""Faults a run survives, injected: ``kill -9`` and Ctrl-C of ``torchsph run`` in a subprocess at
seeded points, a write that fails inside the HDF5 writer, and a full disk (``RLIMIT_FSIZE``).

After each, the committed run file is the uninterrupted run's, dataset for dataset and attribute for
attribute (wall times aside), or the earlier file at ``--out`` is untouched and what is left resumes.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
from pathlib import Path

import h5py
import pytest

import torchsph
from torchsph.cli import main
from torchsph.io.h5frames import FrameStore, partial_path
from torchsph.io.resume import checkpoint_path
from torchsph.trajectory import LoopCheckpoint
from torchsph.trajectory.atomic import WriteError

from fault_injection import assert_same_h5, fail_at, interrupt_when, leftovers, run_limited

#: 419 particles, 21 frames over about 250 steps: long enough to be killed at a chosen frame.
RESOLUTION, T_END, FRAMES = 8, 0.1, 20
#: summary keys that differ between an interrupted and a straight run by design (wall clock, resume point)
UNEQUAL_SUMMARY = ("wall_time_s", "particle_steps_per_s", "resumed", "resumed_from_frame", "resumed_from_step")


def _argv(out: Path, *extra: str) -> list[str]:
    # A checkpoint after every frame: a kill then lands after a chosen checkpointed frame.
    return ["run", "dam-break", "--resolution", str(RESOLUTION), "--t-end", str(T_END), "--frames", str(FRAMES),
            "--out", str(out), "--quiet", "--checkpoint-interval", "0", *extra]


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    """The uninterrupted run, in this process (no pictures: only the run file is compared)."""
    out = tmp_path_factory.mktemp("straight") / "run.h5"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("torchsph.api._save_pictures", lambda *args: None)
        torchsph.run("dam-break", out=out, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    return out


@pytest.fixture
def no_pictures(monkeypatch):
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)


def assert_same_run_file(a: Path, b: Path) -> None:
    assert_same_h5(a, b, unequal={"summary": UNEQUAL_SUMMARY})


# ------------------------------------------------------------------------------------- interrupting a process


class CheckpointFrames:
    """The frames the checkpoint at ``path`` counts (-1 without one), read again only when the file changes."""

    def __init__(self, path: Path) -> None:
        self.path, self._key, self._frames = path, None, -1

    def __call__(self) -> int:
        try:
            stat = os.stat(self.path)
        except FileNotFoundError:
            return -1
        key = (stat.st_ino, stat.st_mtime_ns, stat.st_size)
        if key != self._key:
            try:
                self._frames = LoopCheckpoint.load(self.path).frames
            except FileNotFoundError:  # replaced between the stat and the load: read it next time
                return self._frames
            self._key = key
        return self._frames


def kill_points(seed: int, count: int, low: int, high: int) -> list[int]:
    """``count`` distinct checkpointed-frame counts in ``[low, high)``, drawn from ``seed``, in order."""
    return sorted(random.Random(seed).sample(range(low, high), count))


SIGNALS = [signal.SIGKILL, signal.SIGINT] * 3


@pytest.mark.parametrize("seed", [28])
def test_killed_and_interrupted_at_seeded_points_the_resumed_run_is_the_straight_run(straight, tmp_path, no_pictures,
                                                                                    seed):
    """One run, interrupted six times (kill -9 and SIGINT alternately) at seeded frames, each time
    resumed with ``--resume``: the committed file equals the straight run's. A process that ends
    before its kill point is not counted as exercised: the chain starts over with earlier points."""
    out = tmp_path / "run.h5"
    frames_of = CheckpointFrames(checkpoint_path(out))
    points = kill_points(seed, len(SIGNALS), 2, FRAMES)
    delays = [random.Random(seed + k).uniform(0.0, 0.08) for k in range(len(SIGNALS))]
    for attempt in range(2):
        for path in (out, partial_path(out), checkpoint_path(out)):
            path.unlink(missing_ok=True)
        exercised: list[tuple[str, int, int]] = []
        for index, (point, sig) in enumerate(zip(points, SIGNALS)):
            start = max(frames_of(), 0)
            target = max(point, start + 1)  # never kill before this process wrote a checkpoint of its own
            argv = _argv(out, *(["--resume"] if index else []))
            done = interrupt_when(argv, lambda: frames_of() >= target, sig, delay=delays[index])
            if not done.landed or out.exists():  # it ended, or committed, before the signal came
                # a run that ended on its own ended cleanly, never by an error
                assert done.landed or done.returncode == 0, \
                    f"the run failed before its kill point: {done.stderr[-600:]}"
                break
            exercised.append((signal.Signals(sig).name, target, frames_of()))  # frames_of: what the kill left
            if sig == signal.SIGINT:
                assert done.returncode == 130, done.stderr
                assert done.stderr.strip().splitlines() == [
                    f"torchsph: interrupted; rerun the same command with --resume to continue {out}"], done.stderr
            else:
                assert done.returncode == -signal.SIGKILL
            assert not out.exists() and partial_path(out).exists() and checkpoint_path(out).exists()
        else:
            break
        points = [max(2, p // 2) for p in points]  # ended before a kill: earlier points, once
    else:
        pytest.fail(f"a run ended before its kill point twice; exercised {exercised}")
    assert len(exercised) == len(SIGNALS)
    print("exercised (signal, kill point, checkpointed frames after the kill):", exercised)
    assert main(_argv(out, "--resume")) == 0
    assert_same_run_file(out, straight)
    assert leftovers(tmp_path) == []


# ------------------------------------------------------------------------------------- a write that fails


def _earlier_run_file(out: Path, straight: Path) -> bytes:
    """A committed run file of the same scene already at ``out``: a failed rerun must leave it as it is."""
    shutil.copyfile(straight, out)
    return out.read_bytes()


def test_no_room_for_a_frame_keeps_the_run_resumable(straight, tmp_path, monkeypatch, no_pictures, capsys):
    # The reservation before frame 7 finds the disk full: HDF5 has written nothing of it.
    out = tmp_path / "run.h5"
    before = _earlier_run_file(out, straight)
    fail_at(monkeypatch, FrameStore, "reserve", 0, WriteError("could not write frame 7: No space left on device"),
            when=lambda store, nbytes, what="": what == "frame 7")
    with pytest.raises(SystemExit) as stop:
        main(_argv(out))
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchsph: error: could not write frame 7"), err
    assert "(7 complete frames)" in err[0] and "--resume" in err[0]
    assert out.read_bytes() == before
    assert LoopCheckpoint.load(checkpoint_path(out)).frames == 7
    monkeypatch.undo()
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)
    result = torchsph.run("dam-break", out=out, resume=True, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    assert result.summary["resumed_from_step"] is not None
    assert_same_run_file(out, straight)
    assert leftovers(tmp_path) == []


def test_no_room_for_the_summary_at_the_commit_keeps_every_frame(straight, tmp_path, monkeypatch, no_pictures):
    # Every frame is written; the room for the attributes set at the commit is missing: the partial
    # file keeps all frames, and the resume only commits it.
    out = tmp_path / "run.h5"
    fail_at(monkeypatch, FrameStore, "reserve", 0, WriteError("could not write the summary: Disk quota exceeded"),
            when=lambda store, nbytes, what="": what == "the file's last changes")
    with pytest.raises(WriteError, match=f"\\({FRAMES + 1} complete frames\\)"):
        torchsph.run("dam-break", out=out, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    assert not out.exists()
    monkeypatch.undo()
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)
    result = torchsph.run("dam-break", out=out, resume=True, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    assert result.summary["resumed_from_step"] is not None
    assert_same_run_file(out, straight)
    assert leftovers(tmp_path) == []


def test_hdf5_failing_midway_removes_the_damaged_partial_file(straight, tmp_path, monkeypatch, no_pictures):
    # h5py's own write raises in the middle of frame 5 (after the time and step rows): the partial
    # file is no longer trusted, so it and its checkpoint go; the earlier run file stays.
    out = tmp_path / "run.h5"
    before = _earlier_run_file(out, straight)
    fields_per_frame = 6  # time, step, position, velocity, pressure, density
    fail_at(monkeypatch, h5py.Dataset, "__setitem__", 5 * fields_per_frame + 3, OSError(5, "Input/output error"))
    with pytest.raises(WriteError) as failed:
        torchsph.run("dam-break", out=out, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    message = str(failed.value)
    assert "could not write frame 5" in message and "Input/output error" in message
    assert "damaged" in message and "nothing of this run was kept" in message
    assert "\n" not in message
    assert out.read_bytes() == before and leftovers(tmp_path) == []
    monkeypatch.undo()
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)
    torchsph.run("dam-break", out=out, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    assert_same_run_file(out, straight)


def test_a_checkpoint_that_cannot_be_written_keeps_the_previous_one(straight, tmp_path, monkeypatch, no_pictures):
    # torch.save fails at the 9th checkpoint (a RuntimeError, as torch reports a failed write): the
    # 8th checkpoint and the partial file (one frame more) resume to the straight run.
    out = tmp_path / "run.h5"
    fail_at(monkeypatch, LoopCheckpoint, "save", 8, RuntimeError("[enforce fail at inline_container.cc] unexpected pos"))
    with pytest.raises(WriteError) as failed:
        torchsph.run("dam-break", out=out, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES,
                     checkpoint_interval=0.0)
    assert f"could not write the checkpoint {checkpoint_path(out)}" in str(failed.value)
    assert "(8 complete frames)" in str(failed.value)
    assert LoopCheckpoint.load(checkpoint_path(out)).frames == 8
    monkeypatch.undo()
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)
    torchsph.run("dam-break", out=out, resume=True, resolution=RESOLUTION, t_end=T_END, frame_count=FRAMES)
    assert_same_run_file(out, straight)
    assert leftovers(tmp_path) == []


# ------------------------------------------------------------------------------------- a full disk

@pytest.mark.skipif(os.name != "posix", reason="needs RLIMIT_FSIZE (POSIX)")
def test_a_full_disk_mid_run_is_one_line_and_the_run_resumes(straight, tmp_path, no_pictures):
    # Files limited to 16 KiB less than the straight run file: its first frames fit, its last ones
    # cannot (the reservation before a frame finds there is no room). Before the reservation HDF5 hit
    # the limit itself: the partial file no longer opened and the process segfaulted at exit.
    out = tmp_path / "run.h5"
    before = _earlier_run_file(out, straight)
    done = run_limited(straight.stat().st_size - 16 * 1024, _argv(out), tmp_path)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(err) == 1 and err[0].startswith("torchsph: error: could not write frame "), err
    assert "File too large" in err[0] and "--resume" in err[0] and "Traceback" not in done.stderr
    assert out.read_bytes() == before
    kept = LoopCheckpoint.load(checkpoint_path(out)).frames
    assert 0 < kept < FRAMES + 1 and f"could not write frame {kept} " in err[0]
    assert main(_argv(out, "--resume")) == 0
    assert_same_run_file(out, straight)
    assert leftovers(tmp_path) == []
