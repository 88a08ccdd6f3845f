"""Tests of the run-file animations (GIF/MP4), the validation plots and their CLI subcommands."""

from __future__ import annotations

import json
import shutil
import sys

import pytest
import torch

from PIL import Image  # noqa: E402  (a matplotlib dependency)

import torchsph  # noqa: E402
from torchsph.api import plot_validation  # noqa: E402
from torchsph.cli import main  # noqa: E402
from torchsph.io import Frame, RunFileWriter, read_run_file  # noqa: E402
from torchsph.io.render import render_run  # noqa: E402


def _frames(path) -> int:
    with Image.open(path) as im:
        return im.n_frames


def _size(path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny runs of the scenes with reference curves (a few frames each), and one without."""
    root = tmp_path_factory.mktemp("runs")
    cases = {
        "dam-break": dict(resolution=6, t_end=0.01, frame_interval=0.002),
        "taylor-green": dict(resolution=8, t_end=0.004, frame_interval=0.001),
        "poiseuille": dict(resolution=8, t_end=0.05, frame_interval=0.0225),
        "hydrostatic": dict(resolution=6, t_end=0.02, frame_interval=0.01),
        "lid-driven-cavity": dict(resolution=8, t_end=0.002, frame_interval=0.001),
        "reverse-poiseuille": dict(particle_spacing=0.125, t_end=0.002, frame_interval=0.001),
    }
    out = {}
    for name, kwargs in cases.items():
        out[name] = root / f"{name}.h5"
        torchsph.run(name, out=out[name], **kwargs)
    return out


def test_gif_has_every_frame_at_the_requested_size(runs, tmp_path):
    out = render_run(runs["dam-break"], tmp_path / "movie.gif", size=(3.2, 2.4), dpi=50, progress=False)
    assert out == tmp_path / "movie.gif" and out.stat().st_size > 0
    num_frames = read_run_file(runs["dam-break"]).num_frames
    assert num_frames > 1
    assert _frames(out) == num_frames
    assert _size(out) == (160, 120)
    assert [p.name for p in tmp_path.iterdir()] == ["movie.gif"]  # no temporary file left


@pytest.mark.parametrize("color_by", ["pressure", "density"])
def test_gif_other_colours(runs, tmp_path, color_by):
    out = render_run(runs["hydrostatic"], tmp_path / "m.gif", color_by=color_by, size=(2, 2), dpi=40,
                     progress=False)
    assert _frames(out) == read_run_file(runs["hydrostatic"]).num_frames and _size(out) == (80, 80)


def test_3d_run_renders_a_slice(tmp_path):
    gen = torch.Generator().manual_seed(0)
    writer = RunFileWriter(tmp_path / "cube.h5", particle_type=torch.tensor([0] * 27 + [1] * 9), config={})
    grid = torch.stack(torch.meshgrid(*[torch.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.1
    wall = torch.cat([grid[:9, :2], torch.full((9, 1), -0.1)], 1)
    for t in range(3):
        position = torch.cat([grid + 0.01 * t, wall])
        writer.append(Frame(time=0.1 * t, step=t, position=position, velocity=torch.randn(36, 3, generator=gen),
                            pressure=torch.rand(36, generator=gen), density=torch.ones(36)))
    writer.close()
    out = render_run(tmp_path / "cube.h5", tmp_path / "cube.gif", size=(2, 2), dpi=40, progress=False)
    assert _frames(out) == 3 and _size(out) == (80, 80)


def test_3d_movie_frames_are_the_slice_plot_frame_shows(tmp_path, monkeypatch):
    """Each drawn frame of a 3D run holds the one lattice layer across z that plot_frame shows."""
    import numpy as np

    import torchsph.io.render as render

    resolution = 8
    run_path = tmp_path / "tgv3d.h5"
    torchsph.run("taylor-green-3d", resolution=resolution, max_steps=2, out=run_path)
    run = read_run_file(run_path)
    shown = []

    def write_movie(fig, draw, num_frames, path, **kwargs):
        for t in range(num_frames):
            draw(t)
            points = fig.axes[0].collections[1]  # [0] the walls, [1] the fluid
            shown.append((points.get_offsets().copy(), fig.axes[0].get_title()))
        path.write_bytes(b"drawn")

    monkeypatch.setattr(render, "_write_movie", write_movie)
    render_run(run_path, tmp_path / "tgv3d.gif", progress=False)
    assert len(shown) == run.time.shape[0]
    for t, (offsets, title) in enumerate(shown):
        z = run.position[t][:, 2]
        layer = np.abs(z - z[np.argmin(np.abs(z - 0.5 * (z.min() + z.max())))]) < 0.25 * 2 * np.pi / resolution
        assert len(offsets) == layer.sum() == resolution**2 and "slice |z - " in title
        np.testing.assert_allclose(np.sort(offsets[:, 1]), np.sort(run.position[t][layer, 1]))


def test_mp4(runs, tmp_path):
    import imageio_ffmpeg  # viz extra
    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:
        pytest.skip("imageio-ffmpeg has no ffmpeg binary here")
    out = render_run(runs["dam-break"], tmp_path / "movie.mp4", size=(3.2, 2.4), dpi=50, fps=10, progress=False)
    assert out.stat().st_size > 0
    num_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert num_frames == read_run_file(runs["dam-break"]).num_frames
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    reader.close()
    assert tuple(meta["size"]) == (160, 120)


def test_mp4_without_ffmpeg_suggests_gif(runs, tmp_path, monkeypatch):
    import torchsph.io.render as render

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match=r"ffmpeg.*\.gif"):
        render_run(runs["dam-break"], tmp_path / "movie.mp4", progress=False)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("kwargs,match", [
    (dict(color_by="vorticity"), "color_by must be one of"),
    (dict(fps=0), "fps must be"),
    (dict(size=(0, 2)), "size must be"),
    (dict(dpi=-1), "dpi must be"),
])
def test_bad_arguments(runs, tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        render_run(runs["dam-break"], tmp_path / "m.gif", progress=False, **kwargs)


def test_bad_suffix_and_missing_file(runs, tmp_path):
    with pytest.raises(ValueError, match=r"out must end in \.gif or \.mp4"):
        render_run(runs["dam-break"], tmp_path / "m.avi", progress=False)
    with pytest.raises(FileNotFoundError):
        render_run(tmp_path / "nope.h5", tmp_path / "m.gif", progress=False)


@pytest.mark.parametrize("scene", ["dam-break", "taylor-green", "poiseuille", "hydrostatic", "lid-driven-cavity"])
def test_plot_validation_png(runs, tmp_path, scene):
    out = plot_validation(runs[scene], tmp_path / "v.png", size=(4, 3), dpi=50)
    assert out.stat().st_size > 0
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (200, 150)


def test_plot_validation_without_reference(runs, tmp_path):
    with pytest.raises(ValueError, match="no reference curve.*hydrostatic, dam-break, poiseuille, taylor-green, lid-driven-cavity"):
        plot_validation(runs["reverse-poiseuille"], tmp_path / "v.png")
    assert not (tmp_path / "v.png").exists()


# ----------------------------------------------------------------------------------------------- CLI


def test_cli_render_default_out_and_quiet(runs, tmp_path, capsys):
    run_file = tmp_path / "db.h5"
    shutil.copy(runs["dam-break"], run_file)
    assert main(["render", str(run_file), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert _frames(tmp_path / "db.gif") == read_run_file(run_file).num_frames


def test_cli_render_json(runs, tmp_path, capsys):
    out = tmp_path / "sub" / "p.gif"
    assert main(["render", str(runs["dam-break"]), "--out", str(out), "--color-by", "pressure", "--fps", "5",
                 "--quiet", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == {"run_file": str(runs["dam-break"]), "path": str(out)}
    assert out.stat().st_size > 0


def test_cli_render_rejects_a_bad_colour(runs, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["render", str(runs["dam-break"]), "--color-by", "vorticity"])
    assert exc.value.code == 2
    assert "--color-by" in capsys.readouterr().err


def test_cli_plot_prints_the_path(runs, tmp_path, capsys):
    out = tmp_path / "front.png"
    assert main(["plot", str(runs["dam-break"]), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.stat().st_size > 0


def test_cli_plot_default_out_json(runs, tmp_path, capsys):
    run_file = tmp_path / "tg.h5"
    shutil.copy(runs["taylor-green"], run_file)
    assert main(["plot", str(run_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["path"] == str(tmp_path / "tg_validation.png")
    assert (tmp_path / "tg_validation.png").stat().st_size > 0


@pytest.mark.parametrize("which", ["reverse-poiseuille", "missing"])
def test_cli_plot_errors(runs, tmp_path, capsys, which):
    path = runs[which] if which in runs else tmp_path / "missing.h5"
    with pytest.raises(SystemExit) as exc:
        main(["plot", str(path), "--out", str(tmp_path / "x.png")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert ("no reference curve" in err) if which in runs else ("run file not found" in err)
