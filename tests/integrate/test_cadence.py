"""The output cadence sets no step: the same run at any frame count or end time takes the same steps.

Frames are the states at the first step at or after each frame time; only the last step is
shortened (or slightly stretched) to land on ``t_end``. Fixed-step runs whose frame interval is a
whole number of steps (datasets) keep the step the old frame-landing rule gave, bitwise.
"""

from __future__ import annotations

import dataclasses

import math
import tomllib
from pathlib import Path

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.integrate.loop import simulate
from torchsph.integrate.policies import FrameSchedule, TimeStepRule
from torchsph.trajectory import RunStats

DATASETS = Path(__file__).parents[2] / "datasets"

T_END = 0.02  # [s]: some tens of adaptive steps, of changing length
FIELDS = ("position", "velocity", "pressure", "density")


@pytest.fixture(scope="module")
def scene():
    # C = 0.1 with one sweep: some tens of steps to T_END, of changing length, so that every frame
    # interval below holds several.
    cfg = DamBreakConfig(resolution=8)
    solver = dataclasses.replace(cfg.solver, cfl=0.1, pressure_sweeps=1, artificial_viscosity=0.1)
    return build_scene(dataclasses.replace(cfg, solver=solver))


@pytest.fixture(scope="module")
def start(scene):
    """A sheared start faster than the reference speed: the adaptive step changes at every step."""
    state = scene.state
    height = float(state.position[state.is_fluid, 1].max())
    velocity = torch.zeros_like(state.velocity)
    velocity[:, 0] = 2.0 * scene.reference_speed * state.position[:, 1] / height
    return state.replace(velocity=torch.where(state.is_fluid.unsqueeze(1), velocity, 0.0))


def _run(scene, start, **kwargs):
    stats = RunStats()
    frames = list(simulate(scene, state=start, progress=False, stats=stats, **kwargs))
    return frames, stats


def _same(a, b) -> bool:
    return a.step == b.step and a.time == b.time and all(torch.equal(getattr(a, f), getattr(b, f)) for f in FIELDS)


@pytest.fixture(scope="module")
def every_step(scene, start):
    """The run to T_END with a frame at every step (an interval shorter than any step)."""
    return _run(scene, start, t_end=T_END, frame_interval=1e-9)


def test_the_steps_do_not_depend_on_the_frame_count(scene, start, every_step) -> None:
    steps, stats = every_step
    assert stats.max_dt > 1.5 * stats.min_dt  # the adaptive step varies along the run
    for count in (3, 10, 37):
        frames, run = _run(scene, start, t_end=T_END, frame_interval=T_END / count)
        assert run.steps == stats.steps and run.min_dt == stats.min_dt and run.max_dt == stats.max_dt
        assert len(frames) == count + 1  # every interval holds several steps
        assert frames[-1].step == stats.steps and frames[-1].time == pytest.approx(T_END, abs=1e-15)
        for frame in frames:  # bitwise the state of that step, the final one included
            assert _same(frame, steps[frame.step])
        for k, frame in enumerate(frames[1:-1], start=1):  # the first step at or after k T_END / count
            assert frame.time >= k * T_END / count - 1e-15 > steps[frame.step - 1].time


def test_a_longer_run_takes_the_same_steps_up_to_the_shorter_runs_last(scene, start, every_step) -> None:
    short, _ = every_step
    longer, _ = _run(scene, start, t_end=1.7 * T_END, frame_interval=1e-9)
    assert short[-1].time == pytest.approx(T_END, abs=1e-15) and longer[-1].time == pytest.approx(1.7 * T_END)
    for a, b in zip(short[:-1], longer):
        assert _same(a, b)
    # only the last step differs: it lands on T_END
    assert short[-1].time < longer[len(short) - 1].time


def test_a_resume_checkpoint_is_independent_of_the_cadence_of_the_frames_before_it(scene, start) -> None:
    """A run checkpointed after its frames and resumed gives the uninterrupted run's frames, bitwise,
    with frames that fall between steps."""
    kwargs = dict(t_end=T_END, frame_interval=T_END / 7)
    straight, _ = _run(scene, start, **kwargs)
    saved = []
    head = simulate(scene, state=start, progress=False, on_checkpoint=saved.append, **kwargs)
    for _ in range(4):
        next(head)
    next(head, None)  # resumes the generator past the fourth frame: its checkpoint is handed out
    head.close()
    resumed = list(simulate(scene, resume_from=saved[3], progress=False, **kwargs))
    assert len(resumed) == len(straight) - 4
    for a, b in zip(resumed, straight[4:]):
        assert _same(a, b)


def _old_landing_rule(dt: float, stop: float, time: float) -> float:
    """The fixed step of the earlier loop: the interval to the next frame or end spread over whole steps."""
    remaining = stop - time
    return remaining / max(math.ceil(remaining / dt - 1e-9), 1) if remaining > 0 else dt


@pytest.mark.parametrize("name", ["tgv2d", "dam2d", "ldc2d", "rpf2d", "tgv3d", "ldc3d"])
def test_fixed_steps_of_the_dataset_recipes_are_those_of_the_old_frame_landing(name: str) -> None:
    """``dt`` fixed, frames every ``write_every`` steps (``DatasetRecipe.frame_spacing``, ``run_end``):
    every step bitwise the old rule's, over the first 300 frames of each shipped recipe."""
    dataset = tomllib.loads((DATASETS / name / "recipe.toml").read_text())["dataset"]
    dt = float(dataset["dt"])
    spacing = dt * dataset["write_every"]
    num_frames = min(int(math.floor(dataset["t_end"] / spacing + 1e-6)) + 1, 301)
    t_end = (num_frames - 1) * spacing
    rule = TimeStepRule(smoothing_length=1.0, reference_speed=1.0, viscosity=0.0, max_body_acceleration=0.0,
                        cfl=0.1, fixed_dt=dt)
    frames = FrameSchedule(t_end, spacing, next_time=0.0)
    time, steps, taken = 0.0, 0, 0
    while time < t_end * (1 - 1e-12):
        if frames.due(time, steps, False):
            frames.taken(time, steps)
            taken += 1
        step, _ = rule(0.0, time=time, next_frame=frames.next_time, t_end=t_end, first=False)
        assert step == _old_landing_rule(dt, min(frames.next_time, t_end), time)
        time, steps = time + step, steps + 1
    assert taken == num_frames - 1 and steps == (num_frames - 1) * dataset["write_every"]
