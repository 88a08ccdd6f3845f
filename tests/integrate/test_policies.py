"""The run loop's policies (torchsph.integrate.policies) and the resumable output they feed."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchsph.integrate.policies import (LAST_STEP_STRETCH, FluidGuard, FrameSchedule, NeighbourRebuild, PairSearch,
                                         TimeStepRule)
from torchsph.integrate.batch import concatenate_states
from torchsph.integrate.timestep import time_step_limits
from torchsph.io.resume import ResumableOutput
from torchsph.particles.state import ParticleState
from torchsph.cases import build_scene, default_config
from torchsph.integrate.setup import build_step
from torchsph.scene.files import with_overrides
from torchsph.trajectory import LoopCheckpoint, RunStats, SimulationError


@pytest.fixture(scope="module")
def scene():
    return build_scene(with_overrides(default_config("dam-break"), resolution=8))


def test_frame_schedule_hands_out_every_interval_and_the_last_state() -> None:
    frames = FrameSchedule(t_end=1.0, interval=0.25, next_time=0.0)
    assert frames.due(0.0, 0, done=False)
    frames.taken(0.0, 0)
    assert frames.next_time == 0.25
    assert not frames.due(0.2, 3, done=False)
    assert frames.due(0.2, 3, done=True)  # a run stopped by max_steps ends with a frame
    frames.taken(0.2, 3)
    assert not frames.due(0.2, 3, done=True)  # never twice for one step
    assert frames.due(0.27, 4, done=False)  # the first step past a frame time takes its frame
    frames.taken(0.27, 4)
    assert frames.next_time == 0.5
    frames.taken(0.9, 9)  # a step over two frame times: one frame, the next one after it
    assert frames.next_time == 1.0


_RULE = dict(smoothing_length=0.01, reference_speed=1.0, viscosity=1e-6, max_body_acceleration=9.81, cfl=0.1)


def test_adaptive_time_step_ignores_the_frames_and_lands_only_on_the_end() -> None:
    rule = TimeStepRule(**_RULE)
    limit = time_step_limits(max_speed=0.5, **_RULE)
    for next_frame in (0.0, 0.3 * limit.dt, 1.5 * limit.dt, 1.0):
        assert rule(0.5, time=0.0, next_frame=next_frame, t_end=1.0, first=True) == (limit.dt, limit.limiting)
    # The last step: shortened to the end, or stretched by up to LAST_STEP_STRETCH rather than leave a sliver.
    for left in (0.4 * limit.dt, limit.dt, (1.0 + 0.9 * LAST_STEP_STRETCH) * limit.dt):
        dt, _ = rule(0.5, time=1.0 - left, next_frame=2.0, t_end=1.0, first=False)
        assert dt == 1.0 - (1.0 - left)
    assert rule(0.5, time=1.0 - (1.0 + 1.1 * LAST_STEP_STRETCH) * limit.dt, next_frame=1.0, t_end=1.0,
                first=False)[0] == limit.dt


def test_fixed_time_step_lands_on_frames_only_within_rounding() -> None:
    fixed = TimeStepRule(**_RULE, fixed_dt=1e-4)
    assert fixed(0.5, time=0.0, next_frame=1.0, t_end=1.0, first=False) == (1e-4, None)
    # A frame interval of whole steps: the interval spread over them (the step changes by rounding only).
    dt, limiting = fixed(0.5, time=0.0, next_frame=7e-4, t_end=1.0, first=False)
    assert limiting is None and dt == 7e-4 / 7 and math.isclose(dt, 1e-4, rel_tol=1e-12)
    # Not whole steps: the step stays; the frame is taken at the first step past it.
    assert fixed(0.5, time=0.0, next_frame=1.5e-4, t_end=1.0, first=False) == (1e-4, None)
    assert fixed(0.5, time=1.0 - 0.3e-4, next_frame=2.0, t_end=1.0, first=False)[0] == 1.0 - (1.0 - 0.3e-4)
    with pytest.warns(RuntimeWarning, match="exceeds the") as caught:
        TimeStepRule(**_RULE, fixed_dt=1.0)(0.5, time=0.0, next_frame=10.0, t_end=10.0, first=True)
    assert {str(w.message).split(" the ")[1].split(" ")[0] for w in caught} == {"advective", "body_force"}


def test_neighbour_rebuild_restored_from_its_reference_positions_gives_the_same_pairs(scene) -> None:
    support = build_step(scene).kernel.support_radius
    rebuild = NeighbourRebuild(support=support, skin=0.3 * support, domain=scene.domain, stage_reach=1.0)
    state, pairs, rebuilt = rebuild.pairs(scene.state, 1e-4, 1.0)
    assert rebuilt and rebuild.reference_position is not None
    moved = state.replace(position=state.position + 0.01 * support)
    moved, again, rebuilt = rebuild.pairs(moved, 1e-4, 1.0)
    assert not rebuilt  # well within half the skin: the list is reused
    restored = NeighbourRebuild(support=support, skin=0.3 * support, domain=scene.domain, stage_reach=1.0)
    restored.restore(rebuild.reference_position)
    _, same, rebuilt = restored.pairs(moved, 1e-4, 1.0)
    assert not rebuilt
    assert torch.equal(same.receiver, again.receiver) and torch.equal(same.sender, again.sender)
    far = moved.replace(position=moved.position + 0.2 * support)
    _, _, rebuilt = rebuild.pairs(far, 1e-4, 1.0)
    assert rebuilt
    rebuild.invalidate()
    assert rebuild.reference_position is None


def test_pair_search_keeps_the_scenes_of_a_batch_apart(scene) -> None:
    search = PairSearch(build_step(scene).kernel.support_radius, scene.domain)
    alone = search(scene.state)
    both = search(concatenate_states([scene.state, scene.state]))
    assert both.num_pairs == 2 * alone.num_pairs
    batch = concatenate_states([scene.state, scene.state]).batch
    assert torch.equal(batch[both.receiver], batch[both.sender])


def test_fluid_guard_takes_spilled_fluid_out_and_raises_on_a_blow_up(scene) -> None:
    state = scene.state
    lower, upper = scene.bounds
    fluid = int(torch.nonzero(state.is_fluid)[0])
    position = state.position.clone()
    position[fluid] = torch.tensor([upper[0] + 3 * scene.particle_spacing, 0.2], dtype=position.dtype)
    guard = FluidGuard(bounds=scene.bounds, spill_height=0.1, particle_spacing=scene.particle_spacing,
                       reference_speed=scene.reference_speed)
    stats = RunStats()
    kept, _, taken_out = guard(state.replace(position=position), 5, stats)
    assert taken_out and kept.num_particles == state.num_particles - 1 and stats.spilled == 1
    assert guard.spilled.num_particles == 1 and float(guard.spilled.velocity.abs().max()) == 0.0
    closed = FluidGuard(bounds=scene.bounds, spill_height=None, particle_spacing=scene.particle_spacing,
                        reference_speed=scene.reference_speed)
    with pytest.raises(SimulationError, match="left the closed domain"):
        closed(state.replace(position=position), 5, RunStats())
    fast = state.velocity.clone()
    fast[fluid, 0] = 100.0 * scene.reference_speed
    with pytest.raises(SimulationError, match="exceeds"):
        closed(state.replace(velocity=fast), 5, RunStats())


class _Writer:
    def __init__(self) -> None:
        self.synced = 0
        self.state = "open"

    def sync(self) -> None:
        self.synced += 1

    def close(self) -> None:
        self.state = "closed"

    def abort(self) -> None:
        self.state = "aborted"

    def suspend(self) -> None:
        self.state = "suspended"


def _checkpoint(scene, frames: int) -> LoopCheckpoint:
    return LoopCheckpoint(state=scene.state, step=frames, next_frame_time=0.0, verlet_reference_position=None,
                          t_end=1.0, frame_interval=0.1, stats=RunStats(frames=frames))


def test_resumable_output_checkpoints_every_k_frames_after_syncing(scene, tmp_path) -> None:
    writer = _Writer()
    output = ResumableOutput(writer, tmp_path / "c.pt", None, every=3)
    for frames in range(1, 8):
        output.save(_checkpoint(scene, frames))
    assert writer.synced == 2 and LoopCheckpoint.load(tmp_path / "c.pt").frames == 6
    assert output.interrupt() and writer.state == "suspended"
    output.discard()
    assert writer.state == "aborted" and not (tmp_path / "c.pt").exists()
    assert not ResumableOutput(_Writer(), tmp_path / "none.pt", None).interrupt()  # nothing counts its frames


def test_resumable_output_holds_checkpoints_within_its_interval_and_commits_the_last_at_an_interruption(
        scene, tmp_path, monkeypatch) -> None:
    clock = {"now": 100.0}
    monkeypatch.setattr("torchsph.io.resume.time.monotonic", lambda: clock["now"])
    writer = _Writer()
    output = ResumableOutput(writer, tmp_path / "c.pt", None, min_interval=2.0)
    for frames in range(1, 6):  # 0.5 s of wall time a frame
        output.save(_checkpoint(scene, frames))
        clock["now"] += 0.5
    # the first frame's at once; the next 2 s after it (frame 5); the ones between are held
    assert writer.synced == 2 and LoopCheckpoint.load(tmp_path / "c.pt").frames == 5
    output.save(_checkpoint(scene, 6))
    assert LoopCheckpoint.load(tmp_path / "c.pt").frames == 5
    assert output.interrupt() and writer.state == "suspended"
    assert writer.synced == 3 and LoopCheckpoint.load(tmp_path / "c.pt").frames == 6  # nothing written is lost
    assert output.saved_frames == 6


def test_resumable_output_keeps_the_last_committed_checkpoint_when_the_held_one_cannot_be_written(
        scene, tmp_path, monkeypatch) -> None:
    clock = {"now": 0.0}
    monkeypatch.setattr("torchsph.io.resume.time.monotonic", lambda: clock["now"])
    output = ResumableOutput(_Writer(), tmp_path / "c.pt", None, min_interval=10.0)
    output.save(_checkpoint(scene, 1))
    output.save(_checkpoint(scene, 2))

    def no_room(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(LoopCheckpoint, "save", no_room)
    assert output.interrupt()
    assert output.saved_frames == 1
    monkeypatch.undo()
    assert LoopCheckpoint.load(tmp_path / "c.pt").frames == 1


def test_simulate_takes_the_step_to_integrate(scene) -> None:
    from torchsph.integrate.loop import simulate

    default = list(simulate(scene, t_end=0.004, frame_interval=0.002, progress=False))
    step = build_step(scene)
    given = list(simulate(scene, step=step, t_end=0.004, frame_interval=0.002, progress=False))
    assert len(default) == len(given) == 3
    assert all(torch.equal(a.position, b.position) and a.step == b.step for a, b in zip(default, given))
    heavier = step.replace(config=dataclasses.replace(step.config, viscosity=10 * step.config.viscosity))
    other = list(simulate(scene, step=heavier, t_end=0.004, frame_interval=0.002, progress=False))
    assert not torch.equal(other[-1].velocity, default[-1].velocity)


def test_a_frame_interval_below_the_schedule_resolution_never_overflows_or_stalls():
    """A subnormal interval (t_end = 1e-320 over 100 frames): taken() moves the next frame time past
    the frame it recorded, without the jump's division overflowing."""
    schedule = FrameSchedule(t_end=1e-320, interval=1e-322, next_time=0.0)
    schedule.taken(0.0, 0)
    schedule.taken(1e-320, 1)
    assert schedule.next_time > 1e-320 + schedule._slack
