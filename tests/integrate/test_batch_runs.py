"""``simulate_batched``: each scene of a batch is stepped bitwise as in a batch of its own.

The reference is the same runner with the scene alone (B = 1); ``simulate`` (one scene, no batch
index) agrees to rounding only, since its pinned mean pressure sums the whole state at once.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchsph.cases import CASES
from torchsph.datasets.export import randomised_state
from torchsph.integrate import batch as batch_module
from torchsph.integrate.batch import SceneFailure, SceneFrame, simulate_batched
from torchsph.integrate.loop import simulate
from torchsph.integrate.policies import FluidGuard
from torchsph.trajectory import SimulationError

#: (case, config changes, dt [s], frame interval [s], t_end [s]): a periodic box with a pinned mean
#: pressure, and a tank with particle walls and gravity
CASES_UNDER_TEST = {
    "taylor-green": (dict(resolution=10), 0.004, 0.02, 0.2),
    "dam-break-tank": (dict(particle_spacing=0.1), 0.003, 0.03, 0.3),
}


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread, as dataset generation runs (the bitwise claim is for it)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _scenes(case: str, count: int):
    """``count`` scenes of ``case``, each from its own jittered start (seed k)."""
    changes, dt, interval, t_end = CASES_UNDER_TEST[case]
    spec = CASES[case]
    config = dataclasses.replace(spec.config(), **changes)
    scenes, states = [], []
    for seed in range(count):
        scene = spec.build(config)
        states.append(randomised_state(scene, generator=torch.Generator().manual_seed(seed), jitter=0.2,
                                       relax_iterations=2, initial_fields=spec.initial_fields))
        scenes.append(scene)
    return scenes, states, dict(dt=dt, frame_interval=interval, t_end=t_end)


def _frames(scenes, states, indices, **times) -> dict[int, list[torch.Tensor]]:
    """Positions of every frame of the scenes ``indices``, run as one batch, by scene index."""
    out = {k: [] for k in indices}
    failed = {}
    for event in simulate_batched([scenes[k] for k in indices], states=[states[k] for k in indices], **times):
        if isinstance(event, SceneFrame):
            out[indices[event.scene]].append(event.frame.position.clone())
        else:
            failed[indices[event.scene]] = event.error
    return out, failed


def _equal(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("case", sorted(CASES_UNDER_TEST))
def test_a_scene_is_bitwise_the_same_in_any_batch(case):
    scenes, states, times = _scenes(case, 3)
    alone = {k: _frames(scenes, states, [k], **times)[0][k] for k in range(3)}
    together, failed = _frames(scenes, states, [0, 1, 2], **times)
    reordered, _ = _frames(scenes, states, [2, 0], **times)
    assert not failed
    for k in range(3):
        assert len(alone[k]) == round(times["t_end"] / times["frame_interval"]) + 1
        assert _equal(alone[k], together[k]), f"scene {k} changed in a batch of three"
    for k in (0, 2):
        assert _equal(alone[k], reordered[k]), f"scene {k} changed in a batch of two, reordered"
    assert not torch.equal(alone[0][-1], alone[1][-1])  # the seeds differ: the comparison has teeth


def test_a_batch_of_one_equals_simulate_to_rounding():
    scenes, states, times = _scenes("taylor-green", 1)
    batched = _frames(scenes, states, [0], **times)[0][0]
    single = [f.position for f in simulate(scenes[0], state=states[0], progress=False, **times)]
    assert len(single) == len(batched)
    # float32 positions of order 1 m: the per-scene mean pressure sums in another order (a few ulp per
    # step), nothing else differs
    torch.testing.assert_close(torch.stack(batched), torch.stack(single), rtol=0, atol=5e-6)


def test_a_scene_that_blows_up_leaves_the_others_unchanged(monkeypatch):
    """Scene 1's guard reports a blow-up at step 5: it leaves the batch, the others are as alone."""
    scenes, states, times = _scenes("taylor-green", 3)
    alone = {k: _frames(scenes, states, [k], **times)[0][k] for k in (0, 2)}
    made = []

    class FailingSecond(FluidGuard):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.number = len(made)
            made.append(self)

        def __call__(self, state, step, stats):
            if self.number == 1 and step == 5:
                raise SimulationError(step, float(state.time), "forced")
            return super().__call__(state, step, stats)

    monkeypatch.setattr(batch_module, "FluidGuard", FailingSecond)
    together, failed = _frames(scenes, states, [0, 1, 2], **times)
    assert list(failed) == [1] and failed[1].step == 5
    assert len(together[1]) == 1  # the frame at step 0; the one at step 5 is the failed state
    for k in (0, 2):
        assert _equal(alone[k], together[k])


def test_checkpoints_resume_each_scene_bitwise_in_another_batch():
    scenes, states, times = _scenes("taylor-green", 3)
    straight, _ = _frames(scenes, states, [0, 1, 2], **times)
    saved: dict[int, list] = {0: [], 1: [], 2: []}
    for event in simulate_batched(scenes, states=states, on_checkpoint=lambda k, c: saved[k].append(c), **times):
        pass
    # scene 1 resumed alone from its 4th checkpoint, scenes 0 and 2 together from their 6th
    alone = [e for e in simulate_batched([scenes[1]], resume_from=[saved[1][3]], **times) if isinstance(e, SceneFrame)]
    assert _equal([e.frame.position for e in alone], straight[1][4:])
    pair = [e for e in simulate_batched([scenes[0], scenes[2]], resume_from=[saved[0][5], saved[2][5]], **times)
            if isinstance(e, SceneFrame)]
    assert _equal([e.frame.position for e in pair if e.scene == 0], straight[0][6:])
    assert _equal([e.frame.position for e in pair if e.scene == 1], straight[2][6:])
    with pytest.raises(ValueError, match="same time and step"):
        list(simulate_batched([scenes[0], scenes[1]], resume_from=[saved[0][2], saved[1][3]], **times))


def test_scenes_that_need_another_step_are_refused():
    scenes, states, times = _scenes("taylor-green", 1)
    spec = CASES["taylor-green"]
    other = spec.build(dataclasses.replace(spec.config(), resolution=10, reynolds=50.0))
    with pytest.raises(ValueError, match=r"scenes\[1\] needs another step"):
        next(simulate_batched([scenes[0], other], **times))
    with pytest.raises(ValueError, match="at least one scene"):
        next(simulate_batched([], **times))


def test_joined_pairs_keep_each_scenes_pairs_and_row_pointer():
    from torchsph.integrate.batch import concatenate_states, joined_pairs
    from torchsph.neighbours import find_pairs
    from torchsph.neighbours.csr import _receiver_rows

    scenes, states, _ = _scenes("taylor-green", 2)
    support = scenes[0].kernel.support_radius
    lists = [find_pairs(s.position, cutoff=support, domain=scenes[0].domain) for s in states]
    batch = concatenate_states(states)
    joined = joined_pairs(lists, batch.position)
    n0 = states[0].num_particles
    assert joined.num_particles == batch.num_particles and joined.num_pairs == sum(p.num_pairs for p in lists)
    assert torch.equal(joined.receiver, torch.cat([lists[0].receiver, lists[1].receiver + n0]))
    assert torch.equal(joined.sender, torch.cat([lists[0].sender, lists[1].sender + n0]))
    assert torch.equal(joined.r_ij, torch.cat([lists[0].r_ij, lists[1].r_ij]))
    assert torch.equal(joined.index_cache.row_pointer.long(), _receiver_rows(joined.receiver, joined.num_particles).long())
    assert joined.at(batch.position) is joined  # evaluated at the batch's positions: nothing recomputed
