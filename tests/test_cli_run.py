"""``torchsph run`` at the front door: usage errors on one line, nothing replaced without asking, one writer
per file, runs too large for the machine refused up front, no matplotlib needed, resumes reported."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import torchsph
from torchsph.api import resolve_config
from torchsph.cli import _output, build_parser, main
from torchsph.io.lock import OutputLocked, lock_path, output_lock
from torchsph.io.resume import OutputExists
from torchsph.io.runfile import RunFileWriter, read_run_file
from torchsph.scene.files import config_to_dict, scene_name

REPO = Path(__file__).resolve().parents[1]
TINY = ["--resolution", "6", "--t-end", "0.01", "--frames", "2", "--quiet"]


def _env() -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("TORCHSPH_DEBUG", None)
    return env


@pytest.fixture
def place(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)
    return tmp_path


@pytest.fixture
def no_pictures(monkeypatch):
    """The PNGs take longer than these runs; where they are not under test, none are drawn."""
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)


def _error_line(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


# --------------------------------------------------------------------------------------- usage errors

USAGE_ERRORS = [
    (["run", "dam-break", "--frames", "x"], "torchsph run: error: --frames must be an integer, got 'x'"),
    (["run", "dam-break", "--resolution", "1.5"], "torchsph run: error: --resolution must be an integer, got '1.5'"),
    (["run", "dam-break", "--t-end", "abc"], "torchsph run: error: --t-end must be a number, got 'abc'"),
    (["run", "dam-break", "--t-end=abc"], "torchsph run: error: --t-end must be a number, got 'abc'"),
    (["run", "dam-break", "--integrator", "bad"],
     "torchsph run: error: --integrator must be one of symplectic-euler, rk2, rk4, got 'bad'"),
    (["run", "dam-break", "--integrator", "rk3"],
     "torchsph run: error: --integrator must be one of symplectic-euler, rk2, rk4, got 'rk3'; did you mean rk4?"),
    (["run", "dam-break", "--frmes", "3"], "torchsph run: error: --frmes is not an option of torchsph run; "
                                           "did you mean --frames?"),
    # no abbreviations: a prefix of a flag is a mistyped flag
    (["run", "dam-break", "--frame", "3"], "torchsph run: error: --frame is not an option of torchsph run; "
                                           "did you mean --frames?"),
    (["run", "dam-break", "-x"], "torchsph run: error: -x is not an option of torchsph run (see torchsph run --help)"),
    (["run", "dam-break", "--frames"], "torchsph run: error: --frames must be followed by a value, got none "
                                       "(a value starting with '-': --frames=VALUE)"),
    (["run", "dam-break", "--t-end", "-inf"], "torchsph run: error: --t-end must be followed by a value, got none "
                                              "(a value starting with '-': --t-end=VALUE)"),
    (["run", "dam-break", "--t-end=-inf"], "torchsph: error: --t-end must be a finite number, got -inf"),
    (["run", "dam-break", "--quiet=3"], "torchsph run: error: --quiet takes no value, got '3'"),
    (["run", "dam-break", "extra"], "torchsph run: error: unexpected argument 'extra' (see torchsph run --help)"),
    (["rn"], "torchsph: error: command must be one of run, dataset, render, plot, got 'rn'; did you mean run?"),
    (["--verison"], "torchsph: error: --verison is not an option of torchsph; did you mean --version?"),
    (["render", "run.h5", "--color-by", "speed"],
     "torchsph render: error: --color-by must be one of velocity, pressure, density, got 'speed'"),
    (["plot", "run.h5", "--ot", "x.png"], "torchsph plot: error: --ot is not an option of torchsph plot; "
                                          "did you mean --out?"),
]


@pytest.mark.parametrize("argv, line", USAGE_ERRORS, ids=[" ".join(a) for a, _ in USAGE_ERRORS])
def test_a_usage_error_is_one_line_naming_the_flag(place, capsys, argv, line):
    assert _error_line(capsys, argv) == line
    assert list(place.iterdir()) == []


def test_a_missing_argument_says_what_it_should_be(place, capsys):
    line = _error_line(capsys, ["run"])
    assert line.startswith("torchsph run: error: missing scene: a built-in scene (hydrostatic, dam-break")
    line = _error_line(capsys, ["dataset"])
    assert line.startswith("torchsph dataset: error: missing recipe, --out (recipe: a TOML recipe")


def test_help_still_works(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert out.startswith("usage: torchsph run")
    # the one output-name rule and the one replacement rule
    assert "else runs/<scene file stem>.h5 (runs/<scene name>.h5 for a built-in scene)" in out
    assert "rerun in place" in out and "replaced only with --overwrite" in out and "OUT.lock" in out


# ---------------------------------------------------------------------------------------- output names


@pytest.mark.parametrize("scene, name", [
    ("dam-break", "runs/dam-break.h5"),
    (str(REPO / "examples" / "scenes" / "dam-break-fast.toml"), "runs/dam-break-fast.h5"),
    (str(REPO / "examples" / "scenes" / "dam-break.toml"), "runs/dam-break.h5"),
    (str(REPO / "examples" / "scenes" / "custom-drop.toml"), "runs/custom-drop.h5"),
])
def test_a_scene_file_stem_names_its_run_and_a_built_in_name_its_own(scene, name):
    args = build_parser().parse_args(["run", scene])
    config = resolve_config(scene)
    assert _output(args, config, scene_name(config))[0] == Path(name)


def test_the_readme_first_five_minutes_write_different_files():
    """``run dam-break`` and ``run examples/scenes/dam-break-fast.toml`` differ in config, so they must not
    share a file; ``examples/scenes/dam-break.toml`` shares the built-in's file and its config (reruns in place)."""
    readme = (REPO / "README.md").read_text()
    assert "torchsph run dam-break " in readme and "torchsph run examples/scenes/dam-break-fast.toml" in readme
    assert "runs/dam-break-fast.h5" in readme
    built_in = config_to_dict(resolve_config("dam-break"))
    assert config_to_dict(resolve_config(REPO / "examples" / "scenes" / "dam-break-fast.toml")) != built_in
    assert config_to_dict(resolve_config(REPO / "examples" / "scenes" / "dam-break.toml")) == built_in


# ---------------------------------------------------------------------------------- nothing overwritten


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def test_the_same_run_reruns_in_place_another_needs_overwrite(place, capsys, no_pictures):
    argv = ["run", "dam-break", "--out", "x.h5", *TINY]
    assert main(argv) == 0
    first = read_run_file("x.h5")
    inode = os.stat("x.h5").st_ino
    assert main(argv) == 0  # same scene and config: rerun, the file replaced by the same frames
    again = read_run_file("x.h5")
    assert os.stat("x.h5").st_ino != inode  # a new file moved onto the old one
    for name in ("time", "position", "velocity", "pressure", "density"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
    before = _files(place)
    for changed, named in [(["--t-end", "0.02"], "t_end: 0.01 in the file, 0.02 now"),
                           (["--frames", "3"], "frame_count: 2 in the file, 3 now"),
                           (["--max-steps", "5"], "max_steps: None in the file, 5 now"),
                           (["--integrator", "rk2"], "solver.integrator")]:
        line = _error_line(capsys, argv + changed)
        assert line.startswith("torchsph: error: x.h5 was written ") and named in line, line
        assert line.endswith("pass --overwrite to replace it, or write elsewhere"), line
        assert _files(place) == before  # refused before anything was computed or written
    assert main(argv + ["--t-end", "0.02", "--overwrite", "--json"]) == 0
    assert read_run_file("x.h5").config["t_end"] == 0.02
    assert not lock_path("x.h5").exists()


def test_a_file_that_is_not_a_run_file_or_a_lone_picture_is_not_replaced(place, capsys, no_pictures):
    Path("notes.h5").write_text("my notes\n")
    line = _error_line(capsys, ["run", "dam-break", "--out", "notes.h5", *TINY])
    assert line == ("torchsph: error: notes.h5 exists and is not a torchsph run file; pass --overwrite to replace "
                    "it, or write elsewhere")
    Path("figure.png").write_bytes(b"a picture")
    line = _error_line(capsys, ["run", "dam-break", "--out", "figure.h5", *TINY])
    assert "figure.png exists and is not drawn from a run file figure.h5; pass --overwrite" in line
    line = _error_line(capsys, ["run", "dam-break", "--out", "figure.png", *TINY])
    assert "--out must be a run file path other than its picture (.png)" in line
    assert sorted(p.name for p in place.iterdir()) == ["figure.png", "notes.h5"]
    assert Path("notes.h5").read_text() == "my notes\n" and Path("figure.png").read_bytes() == b"a picture"


def test_the_api_asks_for_overwrite_too(tmp_path, no_pictures):
    out = tmp_path / "api.h5"
    torchsph.run("dam-break", resolution=6, t_end=0.01, frame_count=2, out=out)
    with pytest.raises(OutputExists, match=r"t_end: 0\.01 in the file, 0\.02 now\); pass overwrite=True"):
        torchsph.run("dam-break", resolution=6, t_end=0.02, frame_count=2, out=out)
    result = torchsph.run("dam-break", resolution=6, t_end=0.02, frame_count=2, out=out, overwrite=True)
    assert result.summary["simulated_time_s"] == pytest.approx(0.02)


# ---------------------------------------------------------------------------------------- one writer


def test_a_second_lock_on_the_same_output_is_refused(tmp_path):
    out = tmp_path / "run.h5"
    with output_lock(out) as path:
        assert path.read_text().strip() == str(os.getpid())
        with pytest.raises(OutputLocked, match=rf"run.h5 is locked by another run \(pid {os.getpid()}\)"):
            with output_lock(out):
                pass
    assert not path.exists()
    path.write_text("999999999\n")  # left by a process that is gone: no flock holds it
    with output_lock(out):
        assert path.read_text().strip() == str(os.getpid())


def test_a_second_writer_is_refused_and_a_killed_one_leaves_no_lock(place, capsys, no_pictures):
    out = place / "busy.h5"
    first = subprocess.Popen([sys.executable, "-m", "torchsph", "run", "dam-break", "--resolution", "6",
                              "--t-end", "1000", "--out", str(out), "--quiet"], env=_env(), cwd=place,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (lock_path(out).exists() and lock_path(out).read_text().strip()):
            assert first.poll() is None and time.monotonic() < deadline, "the first run never took the lock"
            time.sleep(0.1)
        line = _error_line(capsys, ["run", "dam-break", "--out", str(out), *TINY])
        assert line == (f"torchsph: error: {out} is locked by another run (pid {first.pid}); wait for it to end or "
                        f"write elsewhere")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    # the kernel dropped the dead run's lock: the next run takes the file over (its frames, if any
    # were checkpointed, are an interrupted run: replaced only with --overwrite)
    assert main(["run", "dam-break", "--out", str(out), "--overwrite", *TINY]) == 0
    assert out.exists() and not lock_path(out).exists()


# ---------------------------------------------------------------------------------------------- memory


def test_a_run_larger_than_the_machine_is_refused_before_its_particles_exist(place, capsys):
    start = time.monotonic()
    line = _error_line(capsys, ["run", "dam-break", "--resolution", "100000", "--quiet"])
    assert time.monotonic() - start < 5
    assert line.startswith("torchsph: error: resolution = 100000: the run's estimated memory must fit the "), line
    assert " available, got " in line and "particles, 42 neighbours each)" in line
    assert list(place.iterdir()) == []  # not even runs/


# ------------------------------------------------------------------------------------------ no matplotlib

_WITHOUT_MATPLOTLIB = """
import sys
sys.modules["matplotlib"] = None  # import matplotlib now raises ImportError
from torchsph.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_without_matplotlib_the_run_file_is_written_and_one_line_says_what_to_install(tmp_path):
    done = subprocess.run([sys.executable, "-c", _WITHOUT_MATPLOTLIB, "run", "dam-break", "--out", "nomp.h5",
                           *TINY], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "nomp.h5").exists() and (tmp_path / "nomp.xdmf").exists()
    assert not list(tmp_path.glob("*.png"))
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and "pip install torchsph[viz]" in lines[0], done.stderr
    assert read_run_file(tmp_path / "nomp.h5").num_frames == 3


# --------------------------------------------------------------------------------------------- resumed


def test_json_says_whether_and_where_a_run_resumed(place, capsys, monkeypatch, no_pictures):
    argv = ["run", "dam-break", "--out", "r.h5", "--resolution", "6", "--t-end", "0.01", "--frames", "4",
            "--quiet", "--json"]
    original = RunFileWriter.append
    appended = []

    def append(self, frame):
        if len(appended) == 3:
            raise KeyboardInterrupt
        original(self, frame)
        appended.append(frame)

    with monkeypatch.context() as patch:
        patch.setattr(RunFileWriter, "append", append)
        assert main(argv) == 130
    capsys.readouterr()
    assert main(argv + ["--resume"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resumed"] is True and summary["resumed_from_frame"] == 2  # the last of the 3 kept frames
    assert summary["resumed_from_step"] == appended[-1].step
    assert main(argv) == 0  # the same run again, from t = 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resumed"] is False and summary["resumed_from_frame"] is None


def test_an_interrupted_run_is_kept_until_resumed_or_overwritten(place, capsys, no_pictures):
    """Ctrl-C leaves OUT.partial and its checkpoint; the same command without --resume refuses to
    throw those frames away, naming --resume and --overwrite; --resume finishes the run."""
    import torchsph.integrate.loop as loop

    out = place / "cut.h5"
    argv = ["run", "dam-break", "--resolution", "6", "--t-end", "0.02", "--frames", "8", "--out", str(out), "--quiet"]
    real = loop.simulate

    def interrupted(*args, **kwargs):
        for k, frame in enumerate(real(*args, **kwargs)):
            if k == 4:
                raise KeyboardInterrupt
            yield frame

    loop_patch = pytest.MonkeyPatch()
    loop_patch.setattr("torchsph.api.simulate", interrupted)
    try:
        assert main(argv) == 130
    finally:
        loop_patch.undo()
    capsys.readouterr()
    line = _error_line(capsys, argv)
    assert line == (f"torchsph: error: {out}.partial holds an interrupted run that resume=True (--resume) "
                    f"continues; pass --overwrite to replace it, or write elsewhere")
    assert main([*argv, "--resume"]) == 0 and out.exists()


def test_warnings_and_a_blow_up_are_one_line_each(place, capsys):
    """A fixed dt over the stability limit: each warning one ``torchsph: warning:`` line (no file, line
    or source), then the blow-up's one line with its step, exit 1, nothing written."""
    (place / "s.toml").write_text('scene = "dam-break"\nresolution = 8\n[solver]\ndt = 0.01\n')
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "s.toml", "--t-end", "0.2", "--quiet"])
    assert exit_info.value.code == 1
    lines = capsys.readouterr().err.splitlines()
    assert lines and all(line.startswith("torchsph: warning: dt = ") for line in lines[:-1]), lines
    assert any("exceeds the advective stability limit" in line for line in lines[:-1]), lines
    assert lines[-1].startswith("torchsph: simulation failed at step "), lines
    assert [p.name for p in place.rglob("*") if p.is_file()] == ["s.toml"]  # runs/ was made, nothing in it


@pytest.mark.parametrize("t_end, status, start", [
    ("5e-324", 2, "torchsph: error: t_end must be large enough that t_end / frames is a positive time [s]"),
    ("1e-320", 1, "torchsph: simulation failed at step 1"),
])
def test_a_vanishing_t_end_is_one_line(place, capsys, t_end, status, start):
    """t_end so small that t_end / frames underflows is refused naming t_end; one that is merely tiny
    runs into a blow-up at its first step, reported in one line (no traceback from the frame schedule)."""
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "dam-break", "--resolution", "8", "--t-end", t_end, "--quiet", "--out", "r.h5"])
    assert exit_info.value.code == status
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(start), lines
    if status == 2:  # refused before anything was written
        assert list(place.iterdir()) == []
