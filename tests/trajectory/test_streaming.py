"""``torchsph.run(out=...)`` streams its frames: O(1) frames alive during the run, the run file holds them."""

from __future__ import annotations

import weakref

import numpy as np
import pytest
import torch

import torchsph
import torchsph.api as api
from torchsph.io import RunFileFrames, read_run_file
from torchsph.trajectory import Frame

#: a small dam break with many frames: 419 particles, one frame per step
CASE = dict(resolution=8, t_end=0.08, frame_interval=0.0004)  # a frame at every step (about 46)


def _watch_frames(monkeypatch) -> list[int]:
    """Record, at each frame the loop hands out, how many frames it handed out earlier are still alive."""
    alive_counts: list[int] = []
    handed_out: list[weakref.ref] = []
    original = api.simulate

    def watched(*args, **kwargs):
        for frame in original(*args, **kwargs):
            alive_counts.append(sum(ref() is not None for ref in handed_out))
            handed_out.append(weakref.ref(frame))
            yield frame

    monkeypatch.setattr(api, "simulate", watched)
    return alive_counts


def test_a_run_with_out_keeps_no_earlier_frame_alive(tmp_path, monkeypatch) -> None:
    alive = _watch_frames(monkeypatch)
    result = torchsph.run("dam-break", out=tmp_path / "run.h5", **CASE)
    assert len(alive) == read_run_file(tmp_path / "run.h5").num_frames > 40
    # At most the previous frame, still named by the loops' variables while the next one is made.
    assert max(alive) <= 1
    assert isinstance(result.frames, RunFileFrames) and len(result.frames) == len(alive)


def test_without_out_or_when_asked_every_frame_is_kept(tmp_path, monkeypatch) -> None:
    alive = _watch_frames(monkeypatch)
    kept = torchsph.run("dam-break", out=tmp_path / "run.h5", keep_frames=True, **CASE)
    assert alive == list(range(len(alive)))  # the check above would see an accumulating run
    assert isinstance(kept.frames, list) and all(isinstance(f, Frame) for f in kept.frames)
    stored = read_run_file(tmp_path / "run.h5")
    assert [f.time for f in kept.frames] == stored.time.tolist()
    assert all(torch.equal(f.position.float(), torch.from_numpy(p)) for f, p in zip(kept.frames, stored.position))
    in_memory = torchsph.run("dam-break", **CASE)
    assert isinstance(in_memory.frames, list) and len(in_memory.frames) == len(kept.frames)
    assert all(torch.equal(a.position, b.position) for a, b in zip(in_memory.frames, kept.frames))
    with pytest.raises(ValueError, match="keep_frames=False needs out="):
        torchsph.run("dam-break", keep_frames=False, **CASE)


def test_the_streamed_summary_equals_the_in_memory_one_to_storage_precision(tmp_path) -> None:
    streamed = torchsph.run("dam-break", out=tmp_path / "run.h5", **CASE)
    in_memory = torchsph.run("dam-break", **CASE)
    for key in ("steps", "rebuilds", "min_dt_s", "max_dt_s", "simulated_time_s", "num_particles"):
        assert streamed.summary[key] == in_memory.summary[key], key
    assert streamed.summary["metrics"].keys() == in_memory.summary["metrics"].keys()
    for key, value in in_memory.summary["metrics"].items():
        assert streamed.summary["metrics"][key] == pytest.approx(value, rel=1e-5), key
    assert read_run_file(tmp_path / "run.h5").summary["metrics"] == streamed.summary["metrics"]


def test_run_file_frames_read_on_access(tmp_path) -> None:
    torchsph.run("dam-break", out=tmp_path / "run.h5", **CASE)
    stored = read_run_file(tmp_path / "run.h5")
    frames = RunFileFrames(tmp_path / "run.h5", like=torch.zeros((), dtype=torch.float64))
    assert len(frames) == stored.num_frames
    last = frames[-1]
    assert last.position.dtype == torch.float64 and last.step == int(stored.step[-1])
    assert np.array_equal(last.position.float().numpy(), stored.position[-1])
    assert [f.time for f in frames[2:5]] == stored.time[2:5].tolist()
    with pytest.raises(IndexError):
        frames[len(frames)]
    tail = read_run_file(tmp_path / "run.h5", frames=slice(-1, None))
    assert tail.num_frames == 1 and np.array_equal(tail.position[0], stored.position[-1])


def test_the_writers_implement_the_one_writer_interface(tmp_path) -> None:
    from torchsph.datasets.bulk import TrajectoryFileWriter
    from torchsph.io import RunFileWriter
    from torchsph.trajectory import FrameWriter

    run_file = RunFileWriter(tmp_path / "run.h5", particle_type=torch.zeros(3, dtype=torch.int64), config={})
    trajectory = TrajectoryFileWriter(tmp_path / "seed.h5", np.zeros(3, dtype=np.int64))
    for writer in (run_file, trajectory):
        assert isinstance(writer, FrameWriter)
        p = torch.rand(3, 2, dtype=torch.float64)
        writer.append(Frame(time=0.0, step=0, position=p, velocity=p, pressure=torch.zeros(3),
                            density=torch.ones(3)))
        assert writer.num_frames == 1
        writer.close()
    assert (tmp_path / "run.h5").exists() and (tmp_path / "seed.h5").exists()
