"""Tests of the run-file writer/reader and the PNG plots."""

from __future__ import annotations

import os
import sys

import h5py
import numpy as np
import pytest
import torch

from torchsph.io import Frame, RunFile, RunFileWriter, plot_curves, plot_frame, plot_front, read_run_file
from torchsph.io.runfile import partial_path
from torchsph.trajectory import SimulationError

N, D = 7, 2
CONFIG = {
    "scene": {"name": "dam-break", "a": 0.057, "n2": [1, 2]},
    "solver": {"dt": 1.0e-4, "kernel": "wendland_c2", "cfl": 0.25},
    "seed": 3,
    "flag": True,
    "none": None,
}


def _particle_type() -> torch.Tensor:
    return torch.tensor([0, 0, 0, 0, 1, 1, 1])


def _frame(t: float, step: int, gen: torch.Generator, **override) -> Frame:
    fields = {
        "position": torch.rand(N, D, generator=gen, dtype=torch.float64),
        "velocity": torch.randn(N, D, generator=gen, dtype=torch.float64),
        "pressure": 1.0e3 * torch.randn(N, generator=gen, dtype=torch.float64),
        "density": 1.0e3 + torch.randn(N, generator=gen, dtype=torch.float64),
    }
    fields.update(override)
    return Frame(time=t, step=step, **fields)


def _leftovers(directory) -> list[str]:
    """Temporary or partial run files left in ``directory``."""
    return sorted(p.name for p in directory.iterdir() if ".tmp-" in p.name or p.name.endswith(".partial"))


def test_round_trip(tmp_path):
    gen = torch.Generator().manual_seed(0)
    frames = [_frame(0.01 * k, 10 * k, gen) for k in range(3)]
    path = tmp_path / "run.h5"
    with RunFileWriter(path, particle_type=_particle_type(), config=CONFIG) as writer:
        for fr in frames:
            writer.append(fr)
        assert writer.num_frames == 3
        writer.set_summary({"wall_s": 1.5, "steps": 20})
        assert not path.exists()  # nothing at the target until close
    assert path.exists()
    assert _leftovers(tmp_path) == []

    run = read_run_file(path)
    assert isinstance(run, RunFile)
    assert run.position.shape == (3, N, D) and run.velocity.shape == (3, N, D)
    assert run.pressure.shape == (3, N) and run.density.shape == (3, N)
    assert run.position.dtype == np.float32
    assert run.time.dtype == np.float64
    np.testing.assert_array_equal(run.time, [0.0, 0.01, 0.02])
    np.testing.assert_array_equal(run.step, [0, 10, 20])
    np.testing.assert_array_equal(run.particle_type, _particle_type().numpy())
    assert run.particle_type.dtype == np.int64
    for name in ("position", "velocity", "pressure", "density"):
        want = np.stack([getattr(fr, name).numpy() for fr in frames])
        np.testing.assert_allclose(getattr(run, name), want, rtol=1e-6, atol=0)
        np.testing.assert_array_equal(getattr(run, name), want.astype(np.float32))
    assert run.config == CONFIG
    assert run.summary == {"wall_s": 1.5, "steps": 20}
    assert (run.num_frames, run.num_particles, run.dim) == (3, N, D)
    last = run.frame(-1)
    assert last.step == 20 and last.position.shape == (N, D)

    with h5py.File(path, "r") as f:
        assert f.attrs["dim"] == D and f.attrs["num_particles"] == N
        assert "torchsph_version" in f.attrs
        assert f["position"].compression == "gzip" and f["position"].compression_opts == 4
        assert f["position"].maxshape[0] is None


def test_appending_a_frame_never_rewrites_a_flushed_one(tmp_path):
    # Compressed chunks hold one frame each, so an append writes new chunks only: a process killed
    # mid-append cannot damage the frames already flushed (with several frames to a chunk, a kill
    # during its rewrite left "filter returned failure" on resume). The byte offsets of the first
    # frames' chunks stay where they were while later frames are appended.
    gen = torch.Generator().manual_seed(0)
    path = tmp_path / "run.h5"
    with RunFileWriter(path, particle_type=_particle_type(), config=CONFIG) as writer:
        offsets = []
        for k in range(4):
            writer.append(_frame(0.01 * k, k, gen))
            with h5py.File(partial_path(path), "r") as f:
                for name in ("position", "velocity", "pressure", "density"):
                    assert f[name].chunks[0] == 1, name
                offsets.append([f["position"].id.get_chunk_info_by_coord((t, 0, 0)).byte_offset for t in range(k + 1)])
    for k in range(1, 4):
        assert offsets[k][:k] == offsets[k - 1]


def test_float64_storage_and_no_summary(tmp_path):
    gen = torch.Generator().manual_seed(1)
    fr = _frame(0.5, 1, gen)
    path = tmp_path / "run64.h5"
    with RunFileWriter(path, particle_type=_particle_type(), config={}, dtype=np.float64) as writer:
        writer.append(fr)
    run = read_run_file(path)
    assert run.position.dtype == np.float64
    np.testing.assert_array_equal(run.position[0], fr.position.numpy())
    assert run.summary is None


def test_exception_in_with_block_leaves_nothing(tmp_path):
    gen = torch.Generator().manual_seed(2)
    path = tmp_path / "run.h5"
    with pytest.raises(RuntimeError, match="boom"):
        with RunFileWriter(path, particle_type=_particle_type(), config=CONFIG) as writer:
            writer.append(_frame(0.0, 0, gen))
            writer.append(_frame(0.1, 1, gen))
            assert os.path.exists(writer.tmp_path)
            raise RuntimeError("boom")
    assert not path.exists()
    assert _leftovers(tmp_path) == []


def test_existing_file_survives_failed_writer(tmp_path):
    gen = torch.Generator().manual_seed(3)
    path = tmp_path / "run.h5"
    with RunFileWriter(path, particle_type=_particle_type(), config={"version": "old"}) as writer:
        writer.append(_frame(0.0, 0, gen))
    before = path.read_bytes()

    with pytest.raises(SimulationError, match="pressure"):
        with RunFileWriter(path, particle_type=_particle_type(), config={"version": "new"}) as writer:
            writer.append(_frame(0.0, 0, gen))
            writer.append(_frame(0.1, 1, gen, pressure=torch.full((N,), float("inf"))))
    assert path.read_bytes() == before
    assert read_run_file(path).config == {"version": "old"}
    assert _leftovers(tmp_path) == []


def test_successful_close_replaces_old_file(tmp_path):
    gen = torch.Generator().manual_seed(4)
    path = tmp_path / "run.h5"
    for version in ("old", "new"):
        writer = RunFileWriter(path, particle_type=_particle_type(), config={"version": version})
        writer.append(_frame(0.0, 0, gen))
        writer.close()
        writer.close()  # idempotent
        assert _leftovers(tmp_path) == []
    assert read_run_file(path).config == {"version": "new"}


def test_close_without_frames_writes_nothing(tmp_path):
    path = tmp_path / "run.h5"
    writer = RunFileWriter(path, particle_type=_particle_type(), config={})
    with pytest.raises(ValueError, match="no frames"):
        writer.close()
    assert not path.exists()
    assert _leftovers(tmp_path) == []


def test_nan_pressure_rejected(tmp_path):
    gen = torch.Generator().manual_seed(5)
    writer = RunFileWriter(tmp_path / "run.h5", particle_type=_particle_type(), config={})
    writer.append(_frame(0.0, 0, gen))
    bad = _frame(0.25, 7, gen)
    bad.pressure[3] = float("nan")
    with pytest.raises(SimulationError, match="pressure") as info:
        writer.append(bad)
    assert "0.25" in str(info.value)
    assert writer.num_frames == 1  # nothing of the rejected frame was written
    writer.append(_frame(0.3, 8, gen))
    writer.close()
    run = read_run_file(tmp_path / "run.h5")
    assert run.num_frames == 2 and np.isfinite(run.pressure).all()


def test_float32_overflow_rejected(tmp_path):
    gen = torch.Generator().manual_seed(6)
    writer = RunFileWriter(tmp_path / "run.h5", particle_type=_particle_type(), config={})
    with pytest.raises(SimulationError, match="velocity"):
        writer.append(_frame(0.0, 0, gen, velocity=torch.full((N, D), 1e40, dtype=torch.float64)))
    writer.abort()


@pytest.mark.parametrize(
    "override",
    [
        {"position": torch.zeros(N + 1, D)},
        {"velocity": torch.zeros(N, D + 1)},
        {"pressure": torch.zeros(N, 1)},
        {"density": torch.zeros(N - 1)},
    ],
)
def test_wrong_shape_rejected(tmp_path, override):
    gen = torch.Generator().manual_seed(7)
    writer = RunFileWriter(tmp_path / "run.h5", particle_type=_particle_type(), config={})
    with pytest.raises(ValueError, match=next(iter(override))):
        writer.append(_frame(0.0, 0, gen, **override))
    writer.abort()
    assert _leftovers(tmp_path) == []


def test_dimension_fixed_by_first_frame(tmp_path):
    gen = torch.Generator().manual_seed(8)
    writer = RunFileWriter(tmp_path / "run.h5", particle_type=_particle_type(), config={})
    writer.append(_frame(0.0, 0, gen))
    three_d = {"position": torch.zeros(N, 3), "velocity": torch.zeros(N, 3)}
    with pytest.raises(ValueError, match="position"):
        writer.append(_frame(0.1, 1, gen, **three_d))
    writer.abort()


def test_bad_constructor_arguments(tmp_path):
    with pytest.raises(ValueError, match="particle_type"):
        RunFileWriter(tmp_path / "a.h5", particle_type=torch.zeros(3, 2, dtype=torch.long), config={})
    with pytest.raises(ValueError, match="config"):
        RunFileWriter(tmp_path / "a.h5", particle_type=_particle_type(), config={"f": object()})
    with pytest.raises(ValueError, match="dtype"):
        RunFileWriter(tmp_path / "a.h5", particle_type=_particle_type(), config={}, dtype=np.float16)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------- plots


def _read_png_shape(path) -> tuple[int, ...]:
    import matplotlib.image as image
    return image.imread(path).shape


@pytest.fixture()
def small_run(tmp_path) -> RunFile:
    gen = torch.Generator().manual_seed(9)
    path = tmp_path / "run.h5"
    with RunFileWriter(path, particle_type=_particle_type(), config=CONFIG) as writer:
        writer.append(_frame(0.0, 0, gen))
        writer.append(_frame(0.1, 1, gen))
    return read_run_file(path)


@pytest.mark.parametrize("color_by", ["pressure", "velocity", "density"])
def test_plot_frame_png_size(tmp_path, small_run, color_by):
    size, dpi = (5, 3), 80
    out = tmp_path / f"frame_{color_by}.png"
    plot_frame(small_run, out, color_by=color_by, size=size, dpi=dpi)
    assert out.stat().st_size > 0
    assert _read_png_shape(out) == (size[1] * dpi, size[0] * dpi, 4)


def test_plot_frame_3d_and_bad_args(tmp_path):
    rng = np.random.default_rng(0)
    run = RunFile(
        time=np.array([0.0]),
        position=rng.random((1, 5, 3)),
        velocity=rng.random((1, 5, 3)),
        pressure=rng.random((1, 5)),
        density=rng.random((1, 5)),
        particle_type=np.array([0, 0, 0, 1, 1]),
        config={},
        summary=None,
    )
    out = tmp_path / "frame3d.png"
    plot_frame(run, out, frame=0)
    assert _read_png_shape(out) == (4 * 120, 6 * 120, 4)
    with pytest.raises(ValueError, match="color_by"):
        plot_frame(run, out, color_by="vorticity")
    with pytest.raises(IndexError):
        plot_frame(run, out, frame=1)


def test_plot_front_png_size(tmp_path):
    t = np.linspace(0.0, 3.0, 20)
    reference = np.array([[0.41, 1.11], [0.84, 1.22], [1.19, 1.44], [1.43, 1.67], [1.63, 1.89]])
    out = tmp_path / "front.png"
    plot_front(t, 1.0 + 0.5 * t**2, reference, out)
    assert out.stat().st_size > 0
    assert _read_png_shape(out) == (4 * 120, 6 * 120, 4)


def test_plot_curves_png(tmp_path):
    x = np.linspace(1.0, 10.0, 10)
    out = tmp_path / "curves.png"
    plot_curves(
        [("a", x, x**2, "k-"), ("b", x, x**3, {"marker": "o"}), ("c", x, x, None)],
        out,
        xlabel="x [m]",
        ylabel="y [m]",
        title="test",
        logy=True,
        size=(4, 3),
        dpi=50,
    )
    assert _read_png_shape(out) == (150, 200, 4)


def test_plot_without_matplotlib_raises(tmp_path, small_run, monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match="viz"):
        plot_frame(small_run, tmp_path / "x.png")
