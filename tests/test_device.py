"""Every case follows the device and dtype it is given, and nothing CPU-only is left on a device's path.

This machine may have no second device, so the checks use two that every torch build has:

* ``meta`` tensors have shapes and no values. A builder that never looks at values builds its whole
  scene there (``META_CASES``); most builders pick wall layers and fluid blocks by boolean masks,
  whose result size depends on the values, which ``meta`` cannot compute.
* For every case, the scene is built and stepped on the CPU while ``torch.device("meta")`` is the
  default device. A factory call (``torch.zeros``, ``torch.tensor``, ``arange``, ...) that is not told
  the scene's device then makes a ``meta`` tensor: it either ends up in the scene, or meets a CPU
  tensor in an operation and raises. Either way the test fails, which is exactly what such a call
  would do on a GPU (a CPU tensor among CUDA ones).
* ``Tensor.numpy`` is patched to raise unless the source line calling it moves the tensor to the CPU
  explicitly first (``x.cpu().numpy()``, ``x.detach().cpu().numpy()``). A bare ``.numpy()`` or an
  ``np.asarray(tensor)`` (which calls ``Tensor.__array__``, hence ``.numpy()``) works on a CPU tensor
  and fails on a CUDA one; the patch makes it fail here. Steps, loop and metrics all run under it,
  with the reference path forced (the fast CPU paths of ``torchsph.backend`` use NumPy on CPU tensors
  by design and are never taken off the CPU).

``benchmarks/gpu.py`` runs this file on a GPU, where ``test_cuda_run_agrees_with_cpu`` also runs.
"""

from __future__ import annotations

import dataclasses
import json
import linecache
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

import torchsph
from torchsph.backend import reference_path
from torchsph.cases import CASES, build_scene, default_config
from torchsph.integrate.setup import build_step

ROOT = Path(__file__).resolve().parents[1]

# The cases whose builders never depend on values (lattices and arithmetic only).
META_CASES = ("poiseuille", "reverse-poiseuille", "taylor-green", "taylor-green-3d")


def small_config(name: str) -> object:
    """The case's default config at the smallest resolution it still builds sensibly."""
    cfg = default_config(name)
    for key, value in (("resolution", 8), ("particle_spacing", 0.125), ("spacing", 0.05)):
        if any(f.name == key for f in dataclasses.fields(cfg)):
            cfg = dataclasses.replace(cfg, **{key: value})
    if name == "lid-driven-cavity-3d":
        cfg = dataclasses.replace(cfg, depth=0.75)  # periodic: more than twice the cutoff
    return cfg


def tensors(obj: object, path: str = "", seen: set[int] | None = None):
    """Every tensor reachable from ``obj`` (dataclasses, modules, containers, torchsph objects), with
    its path: ``(path, tensor)``."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        yield path, obj
    elif isinstance(obj, nn.Module):
        for name, tensor in [*obj.named_parameters(recurse=False), *obj.named_buffers(recurse=False)]:
            yield from tensors(tensor, f"{path}.{name}", seen)
        for name, child in obj.named_children():
            yield from tensors(child, f"{path}.{name}", seen)
        for name, value in vars(obj).items():
            if not name.startswith("_"):
                yield from tensors(value, f"{path}.{name}", seen)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from tensors(getattr(obj, f.name), f"{path}.{f.name}", seen)
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from tensors(value, f"{path}[{i}]", seen)
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from tensors(value, f"{path}[{key!r}]", seen)
    elif type(obj).__module__.startswith("torchsph") and hasattr(obj, "__dict__"):
        for name, value in vars(obj).items():
            yield from tensors(value, f"{path}.{name}", seen)


def _scene_and_step_tensors(scene) -> list[tuple[str, torch.Tensor]]:
    found = list(tensors(scene, "scene")) + list(tensors(build_step(scene), "step"))
    assert any(p.startswith("scene.state.position") for p, _ in found)
    return found


# ------------------------------------------------------------------------------ (a) built where told


@pytest.mark.parametrize("name", META_CASES)
def test_value_free_builders_build_on_meta(name):
    scene = build_scene(small_config(name), device="meta")
    found = _scene_and_step_tensors(scene)
    elsewhere = [(p, t.device) for p, t in found if t.device.type != "meta"]
    assert not elsewhere, f"{name}: tensors not on meta: {elsewhere}"


@pytest.mark.parametrize("name", list(CASES))
def test_every_tensor_follows_device_and_dtype(name):
    with torch.device("meta"):  # any factory call not told the scene's device lands here
        scene = build_scene(small_config(name), device="cpu", dtype=torch.float32)
        found = _scene_and_step_tensors(scene)
    wrong = [(p, t.device, t.dtype) for p, t in found
             if t.device.type != "cpu" or (t.is_floating_point() and t.dtype != torch.float32)]
    assert not wrong, f"{name}: tensors off the scene's device or dtype: {wrong}"


def test_meta_default_catches_a_forgotten_device():
    """The trick above is not vacuous: a factory call without ``device=`` lands on meta."""
    with torch.device("meta"):
        assert torch.zeros(3).device.type == "meta"
        assert torch.tensor([1.0, 2.0]).device.type == "meta"
        assert torch.arange(4).device.type == "meta"


# ------------------------------------------------------------------------------ (b) no CPU-only call

_TORCH_DIR = str(Path(torch.__file__).parent)
_EXPLICIT_CPU = re.compile(r"\.cpu\(\)\s*(\.detach\(\)\s*)?\.numpy\(")


def _numpy_only_after_cpu(real_numpy):
    def numpy(self, *args, **kwargs):
        caller = sys._getframe(1)
        # Past a torch-function mode's frames (and this wrapper, which such a mode calls again).
        while caller.f_code.co_filename.startswith(_TORCH_DIR) or caller.f_code is numpy.__code__:
            caller = caller.f_back
        if caller.f_code is numpy.__code__:
            return real_numpy(self, *args, **kwargs)
        line = linecache.getline(caller.f_code.co_filename, caller.f_lineno)
        if not _EXPLICIT_CPU.search(line):
            raise AssertionError(f"bare Tensor.numpy() at {caller.f_code.co_filename}:{caller.f_lineno}: "
                                 f"{line.strip()!r}; move the tensor with .cpu() first")
        return real_numpy(self, *args, **kwargs)

    return numpy


@pytest.fixture
def numpy_after_cpu_only(monkeypatch):
    monkeypatch.setattr(torch.Tensor, "numpy", _numpy_only_after_cpu(torch.Tensor.numpy))


def test_numpy_patch_bites(numpy_after_cpu_only):
    import numpy as np

    x = torch.ones(3)
    assert x.cpu().numpy().sum() == 3.0
    assert x.detach().cpu().numpy().sum() == 3.0
    with pytest.raises(AssertionError, match="bare Tensor.numpy"):
        x.numpy()
    with pytest.raises(AssertionError, match="bare Tensor.numpy"):
        np.asarray(x)


@pytest.mark.parametrize("name", list(CASES))
def test_every_case_runs_with_nothing_cpu_only_on_its_path(name, numpy_after_cpu_only):
    with reference_path(), torch.device("meta"):
        result = torchsph.run(small_config(name), max_steps=3, device="cpu", dtype=torch.float32)
    assert result.summary["steps"] == 3
    last = result.frames[-1]
    assert last.position.device.type == "cpu" and last.position.dtype == torch.float32
    assert torch.isfinite(last.position).all()


@pytest.mark.parametrize("name", ["dam-break", "poiseuille"])
def test_a_run_file_is_written_from_cpu_copies(name, tmp_path, numpy_after_cpu_only):
    """With ``out=``: the run file, its XDMF index, the pictures and the metrics read back from it."""
    out = tmp_path / f"{name}.h5"
    with reference_path(), torch.device("meta"):
        result = torchsph.run(small_config(name), max_steps=3, out=out, device="cpu", dtype=torch.float32)
    assert out.is_file() and out.with_suffix(".xdmf").is_file() and out.with_suffix(".png").is_file()
    assert result.frames[-1].position.device.type == "cpu"


def test_dataset_generation_follows_device(tmp_path, numpy_after_cpu_only):
    """A dataset run told ``device="cpu"`` (with meta the default device) writes the same trajectories
    as the default run: the export moves what it writes to the CPU itself."""
    import numpy as np

    from torchsph.api import generate_dataset, recipe_from_dict
    from torchsph.datasets.lagrangebench import SPLITS, read_lagrangebench

    recipe = recipe_from_dict({
        "scene": "taylor-green", "resolution": 8, "solver": {"integrator": "symplectic-euler"},
        "dataset": {"name": "2D_TGV_64_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.06, "seed": 7,
                    "splits": {"train": 1, "valid": 1, "test": 1}, "initial": {"jitter": 0.1}},
    })
    with reference_path():
        a = generate_dataset(recipe, tmp_path / "a" / "2D_TGV_64_tiny", progress=False)
        with torch.device("meta"):
            b = generate_dataset(recipe, tmp_path / "b" / "2D_TGV_64_tiny", progress=False, device="cpu")
    assert a.split_seeds == b.split_seeds
    left, right = read_lagrangebench(a.directory), read_lagrangebench(b.directory)
    for split in SPLITS:
        for x, y in zip(getattr(left, split), getattr(right, split), strict=True):
            np.testing.assert_array_equal(x.position, y.position)


# ------------------------------------------------------------------------------ (c) the command line


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "torchsph.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_cli_runs_on_the_device_and_dtype_given(tmp_path):
    out = tmp_path / "tg.h5"
    done = _cli("run", "taylor-green", "--resolution", "8", "--max-steps", "3", "--device", "cpu",
                "--dtype", "float32", "--json", "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["steps"] == 3 and out.is_file()


def test_cli_rejects_an_unknown_device_with_exit_2(tmp_path):
    done = _cli("run", "taylor-green", "--out", str(tmp_path / "x.h5"), "--device", "nosuch", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [done.stderr.strip()]
    assert done.stderr.startswith("torchsph: error: --device: unknown device 'nosuch'")
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("device, says", [("nosuch", "unknown device"), ("meta", "holds shapes")]
                         + ([] if torch.cuda.is_available() else [("cuda:0", "not available")]))
@pytest.mark.parametrize("command", ["run", "dataset"])
def test_cli_names_the_flag_of_a_device_it_cannot_use(tmp_path, capsys, device, says, command):
    from torchsph.cli import main

    target = ["taylor-green", "--out", str(tmp_path / "x.h5")] if command == "run" else \
        [str(tmp_path / "recipe.toml"), "--out", str(tmp_path / "ds")]  # the device is checked first
    with pytest.raises(SystemExit) as exit_:
        main([command, *target, "--device", device, "--quiet"])
    assert exit_.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchsph: error: --device:") and says in lines[0], lines
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "ds").exists()


def test_api_rejects_a_bad_device_or_dtype():
    with pytest.raises(ValueError, match="unknown device"):
        torchsph.run("taylor-green", device="nosuch")
    with pytest.raises(ValueError, match="dtype"):
        torchsph.run("taylor-green", dtype=torch.int64)


# ------------------------------------------------------------------------------ (d) a GPU, where there is one


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here (benchmarks/gpu.py runs this)")
@pytest.mark.parametrize("name", ["dam-break", "taylor-green", "poiseuille", "hydrostatic", "lid-driven-cavity"])
def test_cuda_run_agrees_with_cpu(name):
    """The same scene on CUDA and on the CPU (float64, 20 steps): equal to rounding. Summation order of
    the scatter-adds differs, so bitwise equality is not expected."""
    cfg = small_config(name)
    cpu = torchsph.run(cfg, max_steps=20, dtype=torch.float64)
    cuda = torchsph.run(cfg, max_steps=20, dtype=torch.float64, device="cuda")
    assert cuda.summary["steps"] == cpu.summary["steps"] == 20
    a, b = cpu.frames[-1], cuda.frames[-1]
    assert b.position.device.type == "cuda"
    assert a.time == pytest.approx(b.time, rel=1e-12)
    scale = float(a.position.abs().max())
    torch.testing.assert_close(b.position.cpu(), a.position, rtol=0, atol=1e-9 * scale)
    torch.testing.assert_close(b.velocity.cpu(), a.velocity, rtol=1e-6, atol=1e-9 * (1 + float(a.velocity.abs().max())))


def test_dataset_dtype_is_part_of_the_recipe():
    from torchsph.api import recipe_from_dict

    recipe = recipe_from_dict({
        "scene": "taylor-green", "resolution": 8,
        "dataset": {"name": "2D_TGV_64_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.06,
                    "splits": {"train": 1, "valid": 1, "test": 1}},
    })
    single = recipe.with_dtype(torch.float32)
    assert single.scene.solver.dtype == "float32" and recipe.with_dtype("float32") == single
    assert recipe.with_dtype(None) is recipe
    assert single.fingerprint() != recipe.with_dtype("float64").fingerprint()
