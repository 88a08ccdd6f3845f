"""Runs that survive interruption: ``torchsph.run(..., resume=True)`` / ``torchsph run ... --resume``.

An interrupted run keeps ``<out>.partial`` (every frame flushed so far) and ``<out>.resume.pt`` (the
loop's state after the last complete frame); a resume continues bitwise as if never stopped.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import torch

import torchsph
from torchsph.io.resume import OutputExists
from torchsph.io.resume import checkpoint_path
from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cli import main
from torchsph.integrate.loop import simulate
from torchsph.trajectory import LoopCheckpoint, RunStats, SimulationError
from torchsph.io.runfile import RunFileWriter, partial_path, read_run_file

ARRAYS = ("time", "step", "position", "velocity", "pressure", "density", "particle_type")
#: a small dam break: 419 particles, 50 steps, 11 frames
CASE = dict(resolution=8, t_end=0.02, frame_interval=0.002)
#: a periodic case with shifting and RK4 (4 stages per step)
TGV = dict(resolution=12, t_end=0.05, frame_interval=0.005)
CASES = {"dam-break": CASE, "taylor-green": TGV}


@pytest.fixture(autouse=True)
def _no_pictures(monkeypatch):
    """The PNGs beside each run file take longer than these small runs; they are not under test here."""
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)


def _assert_same_run_file(a, b) -> None:
    ra, rb = read_run_file(a), read_run_file(b)
    for name in ARRAYS:
        assert np.array_equal(getattr(ra, name), getattr(rb, name)), name
    assert ra.config == rb.config


def _leftovers(directory) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith((".partial", ".resume.pt")) or ".tmp-" in p.name)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Uninterrupted runs of each case: ``{scene: (path, summary)}``."""
    directory = tmp_path_factory.mktemp("straight")
    runs = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("torchsph.api._save_pictures", lambda *args: None)
        for scene, kwargs in CASES.items():
            result = torchsph.run(scene, out=directory / f"{scene}.h5", **kwargs)
            runs[scene] = (result.path, result.summary)
    return runs


def _interrupt(monkeypatch, scene: str, out, *, at_frame: int, after_write: bool, **kwargs) -> None:
    """Run until frame ``at_frame`` (0-based) is appended, then raise KeyboardInterrupt (before or after
    the frame reaches the file): the file then holds one frame more than the checkpoint, or as many."""
    original = RunFileWriter.append
    count = {"frames": 0}

    def append(self, frame):
        if count["frames"] == at_frame and not after_write:
            raise KeyboardInterrupt
        original(self, frame)
        if count["frames"] == at_frame:
            raise KeyboardInterrupt
        count["frames"] += 1

    with monkeypatch.context() as patch:
        patch.setattr(RunFileWriter, "append", append)
        with pytest.raises(KeyboardInterrupt):
            torchsph.run(scene, out=out, **{**CASES[scene], **kwargs})


# ---------------------------------------------------------------------------------------------- bitwise


@pytest.mark.parametrize("scene", list(CASES))
@pytest.mark.parametrize("after_write", [True, False], ids=["extra-frame-in-file", "frame-not-written"])
def test_interrupted_then_resumed_is_bitwise_the_straight_run(straight, tmp_path, monkeypatch, scene: str,
                                                              after_write: bool) -> None:
    out = tmp_path / "run.h5"
    _interrupt(monkeypatch, scene, out, at_frame=4, after_write=after_write)
    assert not out.exists()
    assert partial_path(out).exists() and checkpoint_path(out).exists()
    checkpoint = LoopCheckpoint.load(checkpoint_path(out))
    assert checkpoint.frames == 4  # frames 0..3 are checkpointed; frame 4 was being handed out
    with h5py.File(partial_path(out), "r") as f:
        assert f["time"].shape[0] == (5 if after_write else 4)

    result = torchsph.run(scene, out=out, resume=True, **CASES[scene])
    assert result.summary["resumed_from_step"] == checkpoint.step > 0
    _assert_same_run_file(out, straight[scene][0])
    reference = straight[scene][1]
    for key in ("steps", "rebuilds", "min_dt_s", "max_dt_s", "simulated_time_s", "num_particles"):
        assert result.summary[key] == reference[key], key
    assert _leftovers(tmp_path) == []
    # RunResult.frames: all of them, the resumed ones at full precision, earlier ones from the file
    stored = read_run_file(out)
    assert len(result.frames) == stored.num_frames
    assert [f.time for f in result.frames] == stored.time.tolist()
    assert all(f.position.dtype == torch.float64 for f in result.frames)


def test_loop_checkpoint_round_trip_and_simulate_resume(tmp_path) -> None:
    """The loop level: a saved and reloaded checkpoint continues to the same frames, stats and steps."""
    scene = build_scene(DamBreakConfig(resolution=8))
    kwargs = dict(t_end=0.02, frame_interval=0.002, progress=False)
    checkpoints: list[LoopCheckpoint] = []
    stats = RunStats()
    frames = list(simulate(scene, stats=stats, on_checkpoint=checkpoints.append, **kwargs))
    assert len(checkpoints) == len(frames) and [c.frames for c in checkpoints] == list(range(1, len(frames) + 1))
    assert checkpoints[0].verlet_reference_position is None  # the first frame comes before the first build
    checkpoints[6].save(tmp_path / "c.pt")
    loaded = LoopCheckpoint.load(tmp_path / "c.pt")
    assert torch.equal(loaded.state.position, checkpoints[6].state.position)
    assert torch.equal(loaded.state.particle_id, checkpoints[6].state.particle_id)
    assert loaded.stats == checkpoints[6].stats
    resumed_stats = RunStats()
    rest = list(simulate(scene, stats=resumed_stats, resume_from=loaded, **kwargs))
    assert len(rest) == len(frames) - 7
    for a, b in zip(frames[7:], rest):
        assert (a.time, a.step) == (b.time, b.step)
        assert torch.equal(a.position, b.position) and torch.equal(a.pressure, b.pressure)
    assert (resumed_stats.steps, resumed_stats.rebuilds, resumed_stats.frames, resumed_stats.limiting) == \
        (stats.steps, stats.rebuilds, stats.frames, stats.limiting)


def test_simulate_resume_refuses_other_times_and_state() -> None:
    scene = build_scene(DamBreakConfig(resolution=8))
    checkpoints: list[LoopCheckpoint] = []
    list(simulate(scene, t_end=0.004, frame_interval=0.002, progress=False, on_checkpoint=checkpoints.append))
    cp = checkpoints[1]
    with pytest.raises(ValueError, match="frame_interval = 0.001 s, but the run being resumed used"):
        next(simulate(scene, t_end=0.004, frame_interval=0.001, resume_from=cp, progress=False))
    with pytest.raises(ValueError, match="t_end"):
        next(simulate(scene, t_end=0.008, frame_interval=0.002, resume_from=cp, progress=False))
    with pytest.raises(ValueError, match="either state or resume_from"):
        next(simulate(scene, t_end=0.004, frame_interval=0.002, resume_from=cp, state=scene.state, progress=False))
    other = build_scene(DamBreakConfig(resolution=10))
    with pytest.raises(ValueError, match="particles"):
        next(simulate(other, t_end=0.004, frame_interval=0.002, resume_from=cp, progress=False))


# ---------------------------------------------------------------------------------------------- refusals


def test_resume_with_a_changed_config_is_refused_and_keeps_the_files(straight, tmp_path, monkeypatch) -> None:
    out = tmp_path / "run.h5"
    _interrupt(monkeypatch, "dam-break", out, at_frame=3, after_write=True)
    with pytest.raises(ValueError, match=r"another config \(solver\.cfl: 0\.4 in the file, 0\.2 now\)"):
        torchsph.run("dam-break", out=out, resume=True, cfl=0.2, **CASE)
    with pytest.raises(ValueError, match=r"resolution: 8 in the file, 9 now"):
        torchsph.run("dam-break", out=out, resume=True, **{**CASE, "resolution": 9})
    with pytest.raises(ValueError, match=r"frame_interval = 0\.001 s, but the run being resumed used"):
        torchsph.run("dam-break", out=out, resume=True, **{**CASE, "frame_interval": 0.001})
    # refused resumes touch nothing: the right one still continues bitwise
    assert partial_path(out).exists() and checkpoint_path(out).exists()
    torchsph.run("dam-break", out=out, resume=True, **CASE)
    _assert_same_run_file(out, straight["dam-break"][0])


def test_a_damaged_partial_file_is_refused(tmp_path, monkeypatch) -> None:
    out = tmp_path / "run.h5"
    _interrupt(monkeypatch, "dam-break", out, at_frame=3, after_write=False)
    with h5py.File(partial_path(out), "r+") as f:  # garble the last checkpointed frame
        f["pressure"][2] = f["pressure"][2] + 1.0
    with pytest.raises(ValueError, match="does not match the checkpoint"):
        torchsph.run("dam-break", out=out, resume=True, **CASE)
    assert partial_path(out).exists() and checkpoint_path(out).exists()


def test_a_checkpoint_temporary_of_a_killed_process_is_removed(straight, tmp_path) -> None:
    # A process killed while saving its checkpoint leaves .<out>.resume.pt.tmp-<pid>; the next run
    # (or resume) at that path removes it, but not the temporary of a process still running.
    out = tmp_path / "run.h5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".run.h5.resume.pt.tmp-{dead.pid}"
    live = tmp_path / f".run.h5.resume.pt.tmp-{os.getppid()}"
    stale.write_bytes(b"half a checkpoint")
    live.write_bytes(b"someone else's")
    torchsph.run("dam-break", out=out, resume=True, **CASE)
    assert not stale.exists() and live.exists()
    live.unlink()
    assert _leftovers(tmp_path) == []
    _assert_same_run_file(out, straight["dam-break"][0])


def test_resume_needs_out() -> None:
    with pytest.raises(ValueError, match="resume=True needs out="):
        torchsph.run("dam-break", resume=True, **CASE)


# ---------------------------------------------------------------------------------------------- fresh starts


def test_resume_with_nothing_to_resume_starts_from_zero(straight, tmp_path, caplog) -> None:
    out = tmp_path / "run.h5"
    with caplog.at_level(logging.INFO, logger="torchsph.io.resume"):
        result = torchsph.run("dam-break", out=out, resume=True, **CASE)
    assert "nothing to resume" in caplog.text
    assert result.summary["resumed_from_step"] is None
    _assert_same_run_file(out, straight["dam-break"][0])
    assert _leftovers(tmp_path) == []


def test_an_interrupted_run_is_replaced_only_with_overwrite(straight, tmp_path, monkeypatch, caplog) -> None:
    """Without resume=True an interrupted run's frames are kept (the refusal names both ways on);
    overwrite=True starts over."""
    out = tmp_path / "run.h5"
    _interrupt(monkeypatch, "dam-break", out, at_frame=3, after_write=True)
    kept = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(OutputExists, match=r"run\.h5\.partial holds an interrupted run that resume=True \(--resume\) "
                                           r"continues; pass overwrite=True to replace it"):
        torchsph.run("dam-break", out=out, **CASE)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == kept
    with caplog.at_level(logging.INFO, logger="torchsph.io.runfile"):
        torchsph.run("dam-break", out=out, overwrite=True, **CASE)
    assert "replacing the partial run file" in caplog.text
    _assert_same_run_file(out, straight["dam-break"][0])
    assert _leftovers(tmp_path) == []


@pytest.mark.filterwarnings("ignore:dt = .* exceeds")
def test_a_blow_up_keeps_neither_partial_file_nor_checkpoint(tmp_path) -> None:
    """Resuming a blow-up would fail at the same step: nothing is kept, nothing is at ``out``."""
    out = tmp_path / "run.h5"
    # dt = 23 x the advective limit: fluid leaves the tank at step ~7, after three frames were written
    with pytest.raises(SimulationError, match=r"step \d+") as info:
        torchsph.run("dam-break", out=out, resolution=8, t_end=0.2, frame_interval=0.02, dt=0.01)
    assert info.value.step > 4
    assert not out.exists() and _leftovers(tmp_path) == []


def test_cli_resume_flag(tmp_path, capsys) -> None:
    out = tmp_path / "cli.h5"
    args = ["run", "dam-break", "--resolution", "8", "--t-end", "0.004", "--frames", "2", "--out", str(out),
            "--quiet", "--json"]
    assert main(args + ["--resume"]) == 0  # nothing to resume: a fresh run
    assert out.exists() and _leftovers(tmp_path) == []
    assert '"resumed_from_step": null' in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- a real kill


def test_a_run_killed_within_its_checkpoint_interval_redoes_those_frames_bitwise(straight, tmp_path) -> None:
    """A process that dies without cleaning up (``os._exit``, as a kill) within its checkpoint interval
    leaves only the first frame's checkpoint: the resume redoes the frames after it, to the straight run."""
    out = tmp_path / "run.h5"
    code = (f"import os, torchsph\n"
            f"from torchsph.io.runfile import RunFileWriter\n"
            f"append = RunFileWriter.append\n"
            f"def dying(self, frame):\n"
            f"    append(self, frame)\n"
            f"    if self.num_frames == 7:\n"
            f"        os._exit(9)\n"
            f"RunFileWriter.append = dying\n"
            f"torchsph.api._save_pictures = lambda *args: None\n"
            f"torchsph.run('dam-break', out={str(out)!r}, checkpoint_interval=1e6, **{CASE!r})\n")
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=300).returncode == 9
    assert LoopCheckpoint.load(checkpoint_path(out)).frames == 1
    with h5py.File(partial_path(out), "r") as f:
        assert f["time"].shape[0] == 7
    result = torchsph.run("dam-break", out=out, resume=True, **CASE)
    assert result.summary["resumed_from_frame"] == 0
    _assert_same_run_file(out, straight["dam-break"][0])
    assert _leftovers(tmp_path) == []


def test_a_killed_run_resumes_to_the_straight_result(straight, tmp_path) -> None:
    """SIGKILL a run in a subprocess after its first frames: no ``finally`` runs, yet the partial file
    and checkpoint it leaves let a resume finish it bitwise."""
    out = tmp_path / "run.h5"
    # 3x longer than CASE (150 steps): the kill lands mid-run; the first 10 frames are CASE's
    kwargs = dict(resolution=8, t_end=0.06, frame_interval=0.002, checkpoint_interval=0.0)  # a checkpoint a frame
    code = f"import torchsph; torchsph.run('dam-break', out={str(out)!r}, **{kwargs!r})"
    # the same thread count as this process: reductions then add up in the same order
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    try:
        deadline = time.monotonic() + 120.0
        saved = checkpoint_path(out)
        while time.monotonic() < deadline and proc.poll() is None:
            if saved.exists() and LoopCheckpoint.load(saved).frames >= 3:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not out.exists() and partial_path(out).exists() and saved.exists()
    result = torchsph.run("dam-break", out=out, resume=True, **kwargs)
    assert result.summary["resumed_from_step"] is not None
    assert _leftovers(tmp_path) == []
    # the uninterrupted reference, compared frame by frame
    reference = torchsph.run("dam-break", out=tmp_path / "straight.h5", **kwargs)
    _assert_same_run_file(out, reference.path)
    assert result.summary["steps"] == reference.summary["steps"]
    # and its first frames are those of the short straight run, all but the last (whose step landed on
    # the short run's end)
    head = read_run_file(straight["dam-break"][0])
    first = head.num_frames - 1
    assert np.array_equal(read_run_file(out).position[:first], head.position[:first])
    assert np.array_equal(read_run_file(out).step[:first], head.step[:first])
