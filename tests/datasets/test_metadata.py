"""Tests of DatasetMetadata (metadata.json), the statistics and the derived-key rules."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from torchsph.datasets import (
    LAGRANGEBENCH_READ_KEYS,
    DatasetMetadata,
    default_connectivity_radius,
    frame_statistics,
    lagrangebench_directory_name,
)

#: The real 2D TGV metadata.json as printed in LagrangeBench's notebooks/datasets.ipynb
#: (values copied into the project's dataset notes; the stats are rounded there).
TGV2D_METADATA = {
    "case": "TGV",
    "solver": "SPH",
    "density_evolution": False,
    "dim": 2,
    "dx": 0.02,
    "dt": 0.0004,
    "t_end": 5.0,
    "viscosity": 0.01,
    "p_bg_factor": 0.0,
    "g_ext_magnitude": 0.0,
    "artificial_alpha": 0.0,
    "free_slip": False,
    "write_every": 100,
    "is_bc_trick": False,
    "sequence_length_train": 126,
    "num_trajs_train": 100,
    "sequence_length_test": 126,
    "num_trajs_test": 50,
    "num_particles_max": 2500,
    "periodic_boundary_conditions": [True, True, True],
    "bounds": [[0.0, 1.0], [0.0, 1.0]],
    "default_connectivity_radius": 0.029,
    "vel_mean": [3.0e-7, 5.5e-7],
    "vel_std": [6.357e-3, 6.357e-3],
    "acc_mean": [1e-14, -2e-13],
    "acc_std": [8.755e-4, 8.755e-4],
}


def _base(**override) -> DatasetMetadata:
    fields = dict(
        dim=2,
        dx=0.02,
        dt=4e-4,
        write_every=100,
        bounds=((0.0, 1.0), (0.0, 1.0)),
        default_connectivity_radius=0.029,
        periodic_boundary_conditions=(True, True, True),
        num_particles_max=10,
        vel_mean=(0.0, 0.0),
        vel_std=(1.0, 1.0),
        acc_mean=(0.0, 0.0),
        acc_std=(1.0, 1.0),
    )
    fields.update(override)
    return DatasetMetadata(**fields)


# ---------------------------------------------------------------- derived-key rules


@pytest.mark.parametrize(
    ("dx", "radius"),
    [(0.02, 0.029), (0.025, 0.036), (0.05, 0.072), (1 / 24, 0.06), (2 * math.pi / 20, 0.46)],
)
def test_default_connectivity_radius_matches_jax_sph_rounding(dx, radius):
    # Exact equality: the rule rounds to 2 significant digits and returns float(text).
    assert default_connectivity_radius(dx) == radius


@pytest.mark.parametrize("dx", [0.0, -0.1, math.inf, math.nan])
def test_default_connectivity_radius_rejects_bad_dx(dx):
    with pytest.raises(ValueError, match="dx"):
        default_connectivity_radius(dx)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(dim=2, case="TGV", num_particles_max=2500, num_train_frames=100 * 126, write_every=100),
         "2D_TGV_2500_10kevery100"),
        (dict(dim=2, case="RPF", num_particles_max=3200, num_train_frames=20001, write_every=100),
         "2D_RPF_3200_20kevery100"),
        (dict(dim=2, case="DAM", num_particles_max=5740, num_train_frames=50 * 401, write_every=100),
         "2D_DAM_5740_20kevery100"),
        (dict(dim=3, case="LDC", num_particles_max=8160, num_train_frames=9999, write_every=100),
         "3D_LDC_8160_10kevery100"),
        (dict(dim=3, case="TGV", num_particles_max=8000, num_train_frames=200 * 61, write_every=100),
         "3D_TGV_8000_10kevery100"),
    ],
)
def test_directory_name_reproduces_the_official_archives(kwargs, name):
    assert lagrangebench_directory_name(**kwargs) == name


@pytest.mark.parametrize("case", ["TG", "tgv", "TGVX", "T1V"])
def test_directory_name_needs_three_capital_letters(case):
    with pytest.raises(ValueError, match="three capital letters"):
        lagrangebench_directory_name(dim=2, case=case, num_particles_max=1, num_train_frames=10, write_every=1)


# ---------------------------------------------------------------- JSON


def test_real_tgv2d_metadata_parses_and_round_trips():
    meta = DatasetMetadata.from_json(json.dumps(TGV2D_METADATA))
    assert meta.dim == 2 and meta.num_particles_max == 2500
    assert meta.bounds == ((0.0, 1.0), (0.0, 1.0))
    assert meta.periodic_boundary_conditions == (True, True, True)
    assert meta.frame_dt == pytest.approx(0.04, rel=1e-12)
    assert meta.periodic_box == (1.0, 1.0)
    # Byte-for-byte key order and values of jax-sph's generator survive a round trip.
    assert list(meta.to_dict()) == list(TGV2D_METADATA)
    assert meta.to_dict() == TGV2D_METADATA
    assert DatasetMetadata.from_json(meta.to_json()) == meta


def test_round_trip_with_every_optional_key():
    meta = _base(
        case="DAM", solver="EISPH", density_evolution=True, t_end=12.0, viscosity=5e-5, p_bg_factor=0.0,
        g_ext_magnitude=1.0, artificial_alpha=0.1, free_slip=False, is_bc_trick=True,
        sequence_length_train=401, num_trajs_train=50, sequence_length_test=401, num_trajs_test=25,
        sequence_length=400, description="d", scheme="EISPH", kernel="wendland_c2", rho0=1.0, c0=14.1,
        u_ref=1.41, h_factor=1.3, seeds=[1, 2, 3], failed_seeds=[4], statistics_splits=["test", "train"],
        trajectory="one run per seed", chains=3,
        recipe_overrides={"trajectories": 3, "resolution": 16, "t_end": 0.2, "dtype": "float64"},
        periodic_boundary_conditions=(False, False, False), bounds=((-0.1, 5.4), (-0.1, 2.1)),
    )
    assert meta.seeds == (1, 2, 3)  # lists normalised to tuples
    assert meta.statistics_splits == ("train", "test")  # in split order
    assert json.loads(meta.to_json())["recipe_overrides"] == {"trajectories": 3, "resolution": 16, "t_end": 0.2,
                                                              "dtype": "float64"}
    hash(meta)
    text = meta.to_json()
    assert set(json.loads(text)) == {f.name for f in dataclasses.fields(DatasetMetadata)}
    assert DatasetMetadata.from_json(text) == meta
    assert meta.periodic_box is None


def test_unknown_key_lists_the_valid_keys():
    data = dict(TGV2D_METADATA, vel_men=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"unknown metadata key\(s\) \['vel_men'\]; valid keys are .*'vel_mean'"):
        DatasetMetadata.from_json(json.dumps(data))


@pytest.mark.parametrize("key", LAGRANGEBENCH_READ_KEYS)
def test_missing_lagrangebench_key_is_named(key):
    data = {k: v for k, v in TGV2D_METADATA.items() if k != key}
    with pytest.raises(ValueError, match=rf"missing metadata key\(s\) \['{key}'\]; LagrangeBench requires"):
        DatasetMetadata.from_json(json.dumps(data))


def test_invalid_json_is_a_value_error():
    with pytest.raises(ValueError, match="not valid JSON"):
        DatasetMetadata.from_json("{'dim': 2}")
    with pytest.raises(ValueError, match="JSON object"):
        DatasetMetadata.from_json("[1, 2]")


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (dict(dim=4), r"DatasetMetadata\.dim must be 2 or 3"),
        (dict(dim="2"), r"DatasetMetadata\.dim must be an int"),
        (dict(dim=True), r"DatasetMetadata\.dim must be an int, got the bool"),
        (dict(dx=0.0), r"DatasetMetadata\.dx must be > 0"),
        (dict(dt=-1.0), r"DatasetMetadata\.dt must be > 0"),
        (dict(dt=math.nan), r"DatasetMetadata\.dt must be finite"),
        (dict(write_every=0), r"DatasetMetadata\.write_every must be >= 1"),
        (dict(write_every=2.5), r"DatasetMetadata\.write_every must be an int"),
        (dict(bounds=((0.0, 1.0),)), r"DatasetMetadata\.bounds must be a list of dim = 2"),
        (dict(bounds=((0.0, 1.0), (0.0, 0.0))), r"DatasetMetadata\.bounds\[1\] must be \[lo, hi\] with lo < hi"),
        (dict(bounds=((0.0, 1.0), (0.0, 1.0, 2.0))), r"DatasetMetadata\.bounds\[1\] must be \[lo, hi\]"),
        (dict(bounds=((-0.5, 0.5), (0.0, 1.0))), r"every lower bound 0\) for a periodic dataset"),
        (dict(periodic_boundary_conditions=(True,)), r"periodic_boundary_conditions must be a list of \(2, 3\)"),
        (dict(periodic_boundary_conditions=(1, 1, 1)), r"periodic_boundary_conditions\[0\] must be true or false"),
        (dict(default_connectivity_radius=0.0), r"default_connectivity_radius must be > 0"),
        (dict(num_particles_max=0), r"num_particles_max must be >= 1"),
        (dict(vel_mean=(0.0, 0.0, 0.0)), r"vel_mean must be a list of dim = 2"),
        (dict(acc_std=(1.0, 0.0)), r"acc_std must be > 0 in every component"),
        (dict(vel_std="1.0"), r"vel_std must be a list"),
        (dict(viscosity=-1e-3), r"viscosity must be >= 0"),
        (dict(case=3), r"case must be a string"),
        (dict(dx=None), r"DatasetMetadata\.dx is required"),
    ],
)
def test_bad_values_raise_naming_the_field(override, message):
    with pytest.raises(ValueError, match=message):
        _base(**override)


def test_3d_needs_three_periodic_flags():
    with pytest.raises(ValueError, match=r"periodic_boundary_conditions must be a list of \(3,\)"):
        _base(dim=3, bounds=((0, 1),) * 3, periodic_boundary_conditions=(True, True), vel_mean=None,
              vel_std=None, acc_mean=None, acc_std=None)


def test_mixed_periodic_flags_warn():
    with pytest.warns(UserWarning, match="mixed"):
        _base(periodic_boundary_conditions=(True, False, True))


def test_to_json_refuses_incomplete_metadata():
    meta = _base(num_particles_max=None, vel_std=None)
    assert meta.missing_lagrangebench_keys() == ("num_particles_max", "vel_std")
    with pytest.raises(ValueError, match=r"missing \['num_particles_max', 'vel_std'\]"):
        meta.to_json()


# ---------------------------------------------------------------- statistics


def _numpy_reference_statistics(trajectories, box):
    """Independent two-pass reference: explicit loops, round()-based minimum image, float64."""

    def kinematics(position, types):
        r = np.asarray(position, dtype=np.float64)[:, types == 0]
        v = r[1:] - r[:-1]
        if box is not None:
            v = v - box * np.round(v / box)
        return v, v[1:] - v[:-1]

    vel_means, acc_means = [], []
    for position, types in trajectories:
        v, a = kinematics(position, types)
        vel_means.append(v.reshape(-1, v.shape[-1]).mean(axis=0))
        acc_means.append(a.reshape(-1, a.shape[-1]).mean(axis=0))
    vel_mean, acc_mean = np.mean(vel_means, axis=0), np.mean(acc_means, axis=0)
    vel_sq, acc_sq = [], []
    for position, types in trajectories:
        v, a = kinematics(position, types)
        vel_sq.append(((v - vel_mean) ** 2).reshape(-1, v.shape[-1]).mean(axis=0))
        acc_sq.append(((a - acc_mean) ** 2).reshape(-1, a.shape[-1]).mean(axis=0))
    vel_std, acc_std = np.sqrt(np.mean(vel_sq, axis=0)), np.sqrt(np.mean(acc_sq, axis=0))
    return vel_mean, np.where(vel_std < 1e-7, 1, vel_std), acc_mean, np.where(acc_std < 1e-7, 1, acc_std)


def _random_walk_trajectories(box):
    rng = np.random.default_rng(7)
    out = []
    # Different T, N and fluid fractions, so unweighted per-trajectory averaging matters.
    for num_frames, num_particles in ((30, 12), (17, 5), (9, 20)):
        steps = rng.normal(0.0, 0.02, size=(num_frames, num_particles, 2)) + np.array([0.01, -0.005])
        position = rng.uniform(0, 1, size=(1, num_particles, 2)) + np.cumsum(steps, axis=0)
        if box is not None:
            position = np.mod(position, box)
        types = rng.integers(0, 3, size=num_particles)
        types[0] = 0
        out.append((position.astype(np.float32), types))
    return out


@pytest.mark.parametrize("periodic", [True, False])
def test_frame_statistics_match_an_independent_numpy_computation(periodic):
    box = np.array([1.0, 1.0]) if periodic else None
    trajectories = _random_walk_trajectories(box)
    if periodic:  # the data must actually cross the faces, or minimum image is untested
        raw = np.diff(trajectories[0][0].astype(np.float64), axis=0)
        assert np.abs(raw).max() > 0.5
    stats = frame_statistics(trajectories, periodic_box=None if box is None else tuple(box))
    ref = _numpy_reference_statistics(trajectories, box)
    # Both are float64 on the same float32 inputs; only summation order differs (~1e-16 relative).
    for got, want in zip((stats.vel_mean, stats.vel_std, stats.acc_mean, stats.acc_std), ref):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_frame_statistics_do_not_depend_on_chunking():
    trajectories = _random_walk_trajectories(np.array([1.0, 1.0]))
    whole = frame_statistics(trajectories, periodic_box=(1.0, 1.0), frames_per_chunk=1024)
    for chunk in (1, 2, 7):
        part = frame_statistics(trajectories, periodic_box=(1.0, 1.0), frames_per_chunk=chunk)
        for a, b in zip(dataclasses.astuple(whole), dataclasses.astuple(part)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-17)


def test_uniform_translation_gives_exact_mean_and_unit_std_placeholders():
    # x = x0 + U k exactly representable (U a power of two): vel = U, acc = 0, both stds 0 -> 1.
    u = np.array([2.0**-7, -(2.0**-8)])
    position = np.arange(20)[:, None, None] * u + np.linspace(0.1, 0.4, 8)[None, :, None]
    stats = frame_statistics([(position, np.zeros(8, dtype=np.int64))])
    assert stats.vel_mean == tuple(u)
    assert stats.vel_std == (1.0, 1.0) and stats.acc_std == (1.0, 1.0)
    assert stats.acc_mean == (0.0, 0.0)


def test_only_fluid_particles_count():
    fluid = np.cumsum(np.full((10, 3, 2), 0.01), axis=0)
    wall = np.cumsum(np.full((10, 2, 2), 0.5), axis=0)  # fast "walls" that must be ignored
    position = np.concatenate([fluid, wall], axis=1)
    stats = frame_statistics([(position, np.array([0, 0, 0, 1, 2]))])
    np.testing.assert_allclose(stats.vel_mean, (0.01, 0.01), rtol=1e-12)


@pytest.mark.parametrize(
    ("trajectories", "message"),
    [
        ([], "at least one trajectory"),
        ([(np.zeros((2, 3, 2)), np.zeros(3, dtype=int))], "T >= 3"),
        ([(np.zeros((5, 3, 2)), np.ones(3, dtype=int))], "no fluid particles"),
        ([(np.zeros((5, 3, 2)), np.zeros(4, dtype=int))], r"particle_type \[N\]"),
    ],
)
def test_frame_statistics_rejects_bad_input(trajectories, message):
    with pytest.raises(ValueError, match=message):
        frame_statistics(trajectories)


def test_lagrangebench_style_test_metadata_needs_write_every():
    # LagrangeBench's own tests/3D_LJ_* fixture has this key set: no write_every (it is only
    # read by the kinetic-energy metric there) but "solver" and "description".  We require
    # write_every because the frame interval dt * write_every is part of our contract.
    data = {
        "solver": "JAXMD", "dim": 3, "dx": 1.4, "dt": 0.005, "t_end": 10.0,
        "sequence_length_train": 1214, "num_trajs_train": 1, "sequence_length_test": 405, "num_trajs_test": 1,
        "num_particles_max": 3, "periodic_boundary_conditions": [True, True, True],
        "bounds": [[0.0, 5.0]] * 3, "default_connectivity_radius": 3.0,
        "vel_mean": [0.0] * 3, "vel_std": [6e-3] * 3, "acc_mean": [0.0] * 3, "acc_std": [1e-3] * 3,
        "description": "three particles",
    }
    with pytest.raises(ValueError, match=r"missing metadata key\(s\) \['write_every'\]"):
        DatasetMetadata.from_json(json.dumps(data))
    meta = DatasetMetadata.from_json(json.dumps(dict(data, write_every=1)))
    assert meta.solver == "JAXMD" and meta.frame_dt == 0.005
