"""Short versions of benchmarks/stress.py: blow-ups end in a clear ``SimulationError`` and leave no
file; hard starts run finite. Every run here writes a run file and checks what is left on disk."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchsph
from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.trajectory import SimulationError
from torchsph.io.runfile import read_run_file

_SPEC = importlib.util.spec_from_file_location("stress", Path(__file__).parents[2] / "benchmarks" / "stress.py")
stress = importlib.util.module_from_spec(_SPEC)
sys.modules.setdefault("stress", stress)
_SPEC.loader.exec_module(stress)


@pytest.fixture(autouse=True)
def _no_pictures(monkeypatch):
    monkeypatch.setattr("torchsph.api._save_pictures", lambda *args: None)


def _nothing_left(directory: Path) -> bool:
    return not any(directory.iterdir())


def _all_finite(path: Path) -> bool:
    run = read_run_file(path)
    return all(np.isfinite(getattr(run, name)).all() for name in ("time", "position", "velocity", "pressure",
                                                                 "density"))


# ---------------------------------------------------------------------------------------------- blow-ups


@pytest.mark.filterwarnings("ignore:dt = .* exceeds the body_force")
def test_dt_far_beyond_the_limits_warns_then_fails_clearly_and_leaves_no_file(tmp_path) -> None:
    """A fixed dt 23 x the advective limit: check_time_step names the limits, the run fails at a named
    step with the cause, and nothing is at the path (no partial file or checkpoint either)."""
    out = tmp_path / "run.h5"
    with pytest.warns(RuntimeWarning, match="exceeds the advective stability limit"), \
            pytest.raises(SimulationError, match=r"simulation failed at step \d+ \(t = .* s\): ") as info:
        torchsph.run("dam-break", out=out, resolution=8, t_end=0.2, frame_interval=0.02, dt=0.01)
    assert info.value.step > 0 and info.value.cause
    assert _nothing_left(tmp_path)


@pytest.mark.filterwarnings("ignore:dt = .* exceeds")
def test_taylor_green_beyond_the_viscous_limit_blows_up_cleanly(tmp_path) -> None:
    """Periodic, no walls to leave: the blow-up is caught as a runaway speed, long before NaN."""
    out = tmp_path / "tgv.h5"
    with pytest.raises(SimulationError, match="exceeds 20 x the reference speed") as info:
        torchsph.run("taylor-green", out=out, resolution=16, integrator="symplectic-euler", dt=0.2, t_end=4.0,
                     frame_interval=0.4)
    assert 0 < info.value.step < 20
    assert _nothing_left(tmp_path)


@pytest.mark.filterwarnings("ignore:dt = .* exceeds")
def test_a_huge_body_force_blows_up_cleanly(tmp_path) -> None:
    out = tmp_path / "run.h5"
    with pytest.raises(SimulationError, match=r"step \d+"):
        torchsph.run("dam-break", out=out, resolution=8, gravity=1e3, dt=2e-3, t_end=0.05, frame_interval=0.004)
    assert _nothing_left(tmp_path)


def test_a_blow_up_mid_run_writes_only_finite_frames_then_removes_the_file(tmp_path) -> None:
    """The benchmark's run-to-file path: frames written before the blow-up were finite, and the file goes."""
    scene = build_scene(stress._with_solver(DamBreakConfig(resolution=8), dt=0.01))
    seen = []
    outcome = stress._run(scene, tmp_path / "run.h5", t_end=0.2, frame_interval=0.02, on_frame=seen.append)
    assert outcome.error is not None and outcome.failed_step is not None
    assert len(seen) >= 2 and all(bool(torch.isfinite(f.position).all()) for f in seen)
    assert outcome.file == "absent" and _nothing_left(tmp_path)


# ---------------------------------------------------------------------------------------------- hard starts


@pytest.mark.parametrize("amplitude", [0.3, 0.5])
def test_disordered_taylor_green_runs_finite(tmp_path, amplitude: float) -> None:
    scene = stress._jittered(build_scene(TaylorGreenConfig(resolution=16)), amplitude)
    moved = (scene.state.position - build_scene(TaylorGreenConfig(resolution=16)).state.position).abs()
    assert float(moved.max()) > 0.2 * scene.particle_spacing  # really disordered (wrap aside)
    outcome = stress._run(scene, tmp_path / "tgv.h5", t_end=0.3, frame_interval=0.05, max_steps=25,
                          on_frame=lambda frame: None)
    assert outcome.error is None and outcome.stats.steps == 25
    assert _all_finite(tmp_path / "tgv.h5")


def test_disordered_dam_break_runs_finite(tmp_path) -> None:
    scene = stress._jittered(build_scene(DamBreakConfig(resolution=8)), 0.4)
    # t_end beyond 100 steps at the scene's C: max_steps ends the run
    outcome = stress._run(scene, tmp_path / "db.h5", t_end=0.25, frame_interval=0.05, max_steps=100,
                          on_frame=lambda frame: None)
    assert outcome.error is None and outcome.stats.steps == 100
    assert _all_finite(tmp_path / "db.h5")


@pytest.mark.parametrize("case", ["jet", "splash"])
def test_impacts_end_clean_or_with_a_clear_error_and_never_write_non_finite(tmp_path, case: str) -> None:
    a = DamBreakConfig().column_width
    if case == "jet":
        scene = stress._moving_block(DamBreakConfig(resolution=8, column_height=0.5 * a, tank_height=12 * a),
                                     (3.0, 0.0), 0.0)
    else:
        scene = stress._moving_block(DamBreakConfig(resolution=8, column_height=a, tank_height=8 * a),
                                     (0.0, -3.0), a)
    assert scene.reference_speed >= 3.0
    on_frame, detail = stress._generic_record(scene)
    outcome = stress._run(scene, tmp_path / "run.h5", t_end=0.05, frame_interval=0.01, max_steps=100,
                          on_frame=on_frame)
    if outcome.error is None:
        assert _all_finite(tmp_path / "run.h5")
    else:
        assert "simulation failed at step" in outcome.error and not (tmp_path / "run.h5").exists()
    assert detail["fluid_inside_walls_max"] == 0
