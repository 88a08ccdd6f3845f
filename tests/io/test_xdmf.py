"""Tests of the XDMF index beside a run file, and of the VTU export."""

from __future__ import annotations

import os
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import torchsph
from torchsph.io import Frame, RunFileWriter, read_run_file
from torchsph.io.xdmf import write_vtu, write_xdmf

N, T = 6, 4
PTYPE = torch.tensor([0, 0, 0, 0, 1, 1])


def _make_run(path: Path, dim: int, dtype=np.float32, frames: int = T) -> Path:
    gen = torch.Generator().manual_seed(dim)
    writer = RunFileWriter(path, particle_type=PTYPE, config={"scene": "test"}, dtype=dtype)
    for t in range(frames):
        writer.append(Frame(
            time=0.125 * t, step=10 * t,
            position=torch.rand(N, dim, generator=gen, dtype=torch.float64),
            velocity=torch.randn(N, dim, generator=gen, dtype=torch.float64),
            pressure=1e3 * torch.randn(N, generator=gen, dtype=torch.float64),
            density=1e3 + torch.randn(N, generator=gen, dtype=torch.float64),
        ))
    writer.close()
    return path


def _numbers(item: ET.Element, dtype=int) -> list:
    return [dtype(v) for v in item.text.split()]


def _read_item(item: ET.Element, xdmf_dir: Path) -> np.ndarray:
    """Read a DataItem like an XDMF reader would: a whole HDF dataset or a HyperSlab of one."""
    if item.get("ItemType") == "HyperSlab":
        select, source = list(item)
        dims = [int(d) for d in source.get("Dimensions").split()]
        rank = len(dims)
        numbers = _numbers(select)
        start, stride, count = numbers[:rank], numbers[rank:2 * rank], numbers[2 * rank:]
        whole = _read_item(source, xdmf_dir)
        index = tuple(slice(s, s + c * st, st) for s, st, c in zip(start, stride, count))
        return whole[index].reshape([int(d) for d in item.get("Dimensions").split()])
    assert item.get("Format") == "HDF"
    name, dataset = item.text.strip().split(":")
    with h5py.File(xdmf_dir / name, "r") as f:
        data = f[dataset][()]
    assert list(data.shape) == [int(d) for d in item.get("Dimensions").split()]
    return data


@pytest.mark.parametrize("dim,dtype", [(2, np.float32), (3, np.float64)])
def test_hyperslabs_match_the_hdf5_layout(tmp_path, dim, dtype):
    run_path = _make_run(tmp_path / "case.h5", dim, dtype)
    xdmf = write_xdmf(run_path)
    assert xdmf == tmp_path / "case.xdmf"

    root = ET.parse(xdmf).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    (domain,) = list(root)
    (series,) = list(domain)
    assert (series.get("GridType"), series.get("CollectionType")) == ("Collection", "Temporal")
    grids = list(series)
    assert len(grids) == T

    precision = str(np.dtype(dtype).itemsize)
    with h5py.File(run_path, "r") as f:
        shapes = {name: f[name].shape for name in f}
        times = f["time"][()]
    for t, grid in enumerate(grids):
        assert grid.get("GridType") == "Uniform"
        assert float(grid.find("Time").get("Value")) == times[t]
        topology = grid.find("Topology")
        assert topology.get("TopologyType") == "Polyvertex" and int(topology.get("NumberOfElements")) == N
        geometry = grid.find("Geometry")
        assert geometry.get("GeometryType") == {2: "XY", 3: "XYZ"}[dim]

        slabs = {"position": geometry.find("DataItem")}
        for attr in grid.findall("Attribute"):
            assert attr.get("Center") == "Node"
            slabs[attr.get("Name")] = attr.find("DataItem")
        assert set(slabs) == {"position", "velocity", "pressure", "density", "particle_type"}
        assert grid.find("Attribute[@Name='velocity']").get("AttributeType") == "Vector"
        for name in ("pressure", "density", "particle_type"):
            assert grid.find(f"Attribute[@Name='{name}']").get("AttributeType") == "Scalar"

        for name in ("position", "velocity", "pressure", "density"):
            slab = slabs[name]
            assert slab.get("ItemType") == "HyperSlab"
            select, source = list(slab)
            shape = shapes[name]
            rank = len(shape)
            assert select.get("Format") == "XML" and select.get("Dimensions") == f"3 {rank}"
            numbers = _numbers(select)
            assert numbers[:rank] == [t] + [0] * (rank - 1)  # start: frame t
            assert numbers[rank:2 * rank] == [1] * rank  # stride
            assert numbers[2 * rank:] == [1, *shape[1:]]  # count: one whole frame
            assert [int(d) for d in slab.get("Dimensions").split()] == list(shape[1:])
            assert [int(d) for d in source.get("Dimensions").split()] == list(shape)
            assert (source.get("NumberType"), source.get("Precision")) == ("Float", precision)
            # A bare file name: the pair can be moved together.
            assert source.text.strip() == f"case.h5:/{name}"
        ptype = slabs["particle_type"]
        assert ptype.get("Format") == "HDF" and ptype.text.strip() == "case.h5:/particle_type"
        assert (ptype.get("NumberType"), ptype.get("Precision")) == ("Int", "8")

    # Reading the slabs with h5py gives each frame's data.
    run = read_run_file(run_path)
    for t, grid in enumerate(grids):
        np.testing.assert_array_equal(_read_item(grid.find("Geometry/DataItem"), tmp_path), run.position[t])
        for attr in grid.findall("Attribute"):
            name = attr.get("Name")
            want = run.particle_type if name == "particle_type" else getattr(run, name)[t]
            np.testing.assert_array_equal(_read_item(attr.find("DataItem"), tmp_path), want)


def test_moved_pair_still_resolves(tmp_path):
    (tmp_path / "a").mkdir()
    run_path = _make_run(tmp_path / "a" / "run.h5", 2)
    write_xdmf(run_path)
    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "a", moved)
    shutil.rmtree(tmp_path / "a")
    grid = ET.parse(moved / "run.xdmf").getroot().find("Domain/Grid/Grid")
    position = _read_item(grid.find("Geometry/DataItem"), moved)
    np.testing.assert_array_equal(position, read_run_file(moved / "run.h5").position[0])


def test_write_is_atomic_and_replaces(tmp_path):
    run_path = _make_run(tmp_path / "r.h5", 2)
    (tmp_path / "r.xdmf").write_text("stale")
    write_xdmf(run_path)
    assert ET.parse(tmp_path / "r.xdmf").getroot().tag == "Xdmf"
    assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"]  # no temporary file left


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="run file not found"):
        write_xdmf(tmp_path / "missing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(ValueError, match="not a torchsph run file"):
        write_xdmf(tmp_path / "other.h5")
    with pytest.raises(ValueError, match="d = 2 or 3"):
        write_xdmf(_make_run(tmp_path / "line.h5", 1))
    assert not (tmp_path / "line.xdmf").exists()


def test_api_run_writes_the_xdmf_beside_the_run_file(tmp_path):
    out = tmp_path / "db.h5"
    torchsph.run("dam-break", resolution=6, t_end=0.002, frame_interval=0.001, out=out)
    xdmf = tmp_path / "db.xdmf"
    assert xdmf.exists()
    grids = ET.parse(xdmf).getroot().findall("Domain/Grid/Grid")
    run = read_run_file(out)
    assert len(grids) == run.num_frames
    np.testing.assert_array_equal(_read_item(grids[-1].find("Geometry/DataItem"), tmp_path), run.position[-1])


def test_vtu_export_reads_back_with_meshio(tmp_path):
    import meshio  # test extra
    run_path = _make_run(tmp_path / "v.h5", 2)
    paths = write_vtu(run_path, tmp_path / "vtk")
    run = read_run_file(run_path)
    assert [p.name for p in paths] == [f"v_{t:05d}.vtu" for t in range(T)]
    for t, path in enumerate(paths):
        mesh = meshio.read(path)
        np.testing.assert_array_equal(mesh.points[:, :2], run.position[t])
        np.testing.assert_array_equal(mesh.points[:, 2], 0.0)
        np.testing.assert_array_equal(mesh.point_data["velocity"][:, :2], run.velocity[t])
        for name in ("pressure", "density"):
            np.testing.assert_array_equal(mesh.point_data[name], getattr(run, name)[t])
        np.testing.assert_array_equal(mesh.point_data["particle_type"], run.particle_type)
        assert mesh.cells[0].type == "vertex" and len(mesh.cells[0].data) == N
    pvd = ET.parse(tmp_path / "vtk" / "v.pvd").getroot()
    entries = pvd.findall("Collection/DataSet")
    assert [float(e.get("timestep")) for e in entries] == list(run.time)
    assert [e.get("file") for e in entries] == [p.name for p in paths]


def test_vtk_xdmf_reader_reads_every_frame(tmp_path):
    """ParaView's "XDMF Reader" (VTK's vtkXdmfReader), where the vtk package is installed."""
    import vtkmodules.vtkIOXdmf2 as xdmf2  # test extra: ParaView's XDMF reader
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline

    run_path = _make_run(tmp_path / "p.h5", 2)
    reader = xdmf2.vtkXdmfReader()
    reader.SetFileName(str(write_xdmf(run_path)))
    reader.UpdateInformation()
    steps = reader.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    run = read_run_file(run_path)
    np.testing.assert_allclose(steps, run.time)
    for t, time in enumerate(steps):
        reader.UpdateTimeStep(time)
        grid = reader.GetOutputDataObject(0)
        assert grid.GetNumberOfPoints() == N
        np.testing.assert_array_equal(vtk_to_numpy(grid.GetPoints().GetData())[:, :2], run.position[t])
        data = grid.GetPointData()
        np.testing.assert_array_equal(vtk_to_numpy(data.GetArray("velocity"))[:, :2], run.velocity[t])
        np.testing.assert_array_equal(vtk_to_numpy(data.GetArray("pressure")), run.pressure[t])
        np.testing.assert_array_equal(vtk_to_numpy(data.GetArray("particle_type")), run.particle_type)
