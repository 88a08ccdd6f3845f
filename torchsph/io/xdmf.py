"""Open a run file in ParaView or VisIt: an XDMF index beside it, or VTU files.

:func:`write_xdmf` writes ``<run>.xdmf`` next to ``<run>.h5``: a small XML
file (XDMF 3) that points into the run file's HDF5 datasets (layout in
:mod:`torchsph.io.runfile`) without copying any data::

    Xdmf/Domain/Grid  GridType="Collection" CollectionType="Temporal"
      Grid  GridType="Uniform"            one per frame t = 0 .. T-1
        Time       Value = time[t]  [s]
        Topology   Polyvertex, N single-node cells (connectivity implicit)
        Geometry   XY (d = 2) or XYZ (d = 3): HyperSlab position[t]   [N, d]  [m]
        Attribute  velocity       Vector  HyperSlab velocity[t]  [N, d]  [m/s]
        Attribute  pressure       Scalar  HyperSlab pressure[t]  [N]     [Pa]
        Attribute  density        Scalar  HyperSlab density[t]   [N]     [kg/m^3]
        Attribute  particle_type  Scalar  particle_type          [N]     (0 = fluid)

Every HyperSlab holds a 3 x rank ``start / stride / count`` block
(``t 0 [0]``, ``1 1 [1]``, ``1 N [d]``) over the full dataset.  The HDF5
file is referenced by its bare name, relative to the XDMF file, so the pair
can be moved or copied together.

ParaView opens the ``.xdmf`` with its "Xdmf3 Reader" (or "Xdmf Reader");
meshio's XDMF readers cannot (they support neither HyperSlab DataItems nor
a geometry that changes per frame), so :func:`write_vtu` converts a run file
to one ``.vtu`` file per frame plus a ``.pvd`` time index with meshio, for
tools that read VTK only.
"""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np

from torchsph.trajectory.atomic import building

__all__ = ["write_xdmf", "write_vtu"]

logger = logging.getLogger(__name__)

#: Per-frame fields: XDMF attribute type; position is the geometry.
_ATTRIBUTES: dict[str, str] = {"velocity": "Vector", "pressure": "Scalar", "density": "Scalar"}
_GEOMETRY_TYPES = {2: "XY", 3: "XYZ"}


def _number_type(dtype: np.dtype) -> tuple[str, str]:
    """XDMF (NumberType, Precision) of a numpy dtype."""
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.floating):
        kind = "Float"
    elif np.issubdtype(dtype, np.unsignedinteger):
        kind = "UInt"
    elif np.issubdtype(dtype, np.integer):
        kind = "Int"
    else:
        raise ValueError(f"no XDMF number type for dtype {dtype}")
    return kind, str(dtype.itemsize)


def _dims(shape: tuple[int, ...]) -> str:
    return " ".join(str(int(s)) for s in shape)


def _hdf_item(parent: ET.Element, h5_name: str, dataset: h5py.Dataset) -> ET.Element:
    """A DataItem that is a whole HDF5 dataset."""
    kind, precision = _number_type(dataset.dtype)
    item = ET.SubElement(parent, "DataItem", Format="HDF", NumberType=kind, Precision=precision,
                         Dimensions=_dims(dataset.shape))
    item.text = f"{h5_name}:/{dataset.name.lstrip('/')}"
    return item


def _frame_slab(parent: ET.Element, h5_name: str, dataset: h5py.Dataset, t: int) -> ET.Element:
    """A HyperSlab DataItem: frame ``t`` of a [T, N] or [T, N, d] dataset, of shape [N] or [N, d]."""
    shape = dataset.shape
    rank = len(shape)
    slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Type="HyperSlab",
                         Dimensions=_dims(shape[1:]))
    start = [t] + [0] * (rank - 1)
    stride = [1] * rank
    count = [1, *shape[1:]]
    select = ET.SubElement(slab, "DataItem", Format="XML", NumberType="Int", Precision="4",
                           Dimensions=f"3 {rank}")
    select.text = f"{_dims(start)} {_dims(stride)} {_dims(count)}"
    _hdf_item(slab, h5_name, dataset)
    return slab


def write_xdmf(run_file_path: str | os.PathLike[str]) -> Path:
    """Write ``<run>.xdmf`` beside a run file, indexing its frames for ParaView/VisIt.

    The XDMF file holds no data: each frame's geometry (``position[t]``
    [N, d] in [m]) and attributes (``velocity[t]`` [N, d] [m/s],
    ``pressure[t]`` / ``density[t]`` [N] in [Pa] / [kg/m^3], and the static
    ``particle_type`` [N]) are HyperSlab selections into the run file,
    referenced by its file name relative to the XDMF file.  Written
    atomically (temporary file, then :func:`os.replace`); an existing XDMF
    file is replaced.

    Args:
        run_file_path: A run file written by
            :class:`~torchsph.io.runfile.RunFileWriter`, with d = 2 or 3.

    Returns:
        The path of the XDMF file (the run file's path with suffix ``.xdmf``).

    Raises:
        FileNotFoundError: If the run file does not exist.
        ValueError: If it is not a run file with frames, its shapes are
            inconsistent, d is not 2 or 3, or its name contains ``:``
            (XDMF's file/dataset separator).
    """
    run_path = Path(run_file_path)
    if not run_path.is_file():
        raise FileNotFoundError(f"run file not found: {run_path}")
    if ":" in run_path.name:
        raise ValueError(f"run_file_path: an XDMF reference cannot name a file containing ':', got {run_path.name!r}")
    h5_name = run_path.name
    out = run_path.with_suffix(".xdmf")

    with h5py.File(run_path, "r") as f:
        missing = [name for name in ("time", "position", "particle_type", *_ATTRIBUTES) if name not in f]
        if missing:
            raise ValueError(f"{run_path} is not a torchsph run file (missing {', '.join(missing)})")
        times = np.asarray(f["time"][()], dtype=np.float64)
        pos = f["position"]
        num_frames, n = int(times.shape[0]), int(f["particle_type"].shape[0])
        if num_frames == 0:
            raise ValueError(f"{run_path} has no frames")
        if pos.ndim != 3 or pos.shape[:2] != (num_frames, n):
            raise ValueError(f"{run_path}: position has shape {pos.shape}, expected [T={num_frames}, N={n}, d]")
        dim = int(pos.shape[2])
        if dim not in _GEOMETRY_TYPES:
            raise ValueError(f"{run_path}: XDMF output supports d = 2 or 3, got d = {dim}")
        for name in _ATTRIBUTES:
            want = pos.shape if name == "velocity" else (num_frames, n)
            if f[name].shape != want:
                raise ValueError(f"{run_path}: {name} has shape {f[name].shape}, expected {want}")

        root = ET.Element("Xdmf", Version="3.0")
        domain = ET.SubElement(root, "Domain")
        series = ET.SubElement(domain, "Grid", Name=run_path.stem, GridType="Collection", CollectionType="Temporal")
        for t in range(num_frames):
            grid = ET.SubElement(series, "Grid", Name=f"frame_{t:05d}", GridType="Uniform")
            ET.SubElement(grid, "Time", Value=repr(float(times[t])))
            # Polyvertex without a connectivity DataItem: N implicit single-node cells.
            ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n),
                          NodesPerElement="1")
            geometry = ET.SubElement(grid, "Geometry", GeometryType=_GEOMETRY_TYPES[dim])
            _frame_slab(geometry, h5_name, pos, t)
            for name, kind in _ATTRIBUTES.items():
                attr = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center="Node")
                _frame_slab(attr, h5_name, f[name], t)
            attr = ET.SubElement(grid, "Attribute", Name="particle_type", AttributeType="Scalar", Center="Node")
            _hdf_item(attr, h5_name, f["particle_type"])

    ET.indent(root, space=" ")
    with building(out) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(b'<?xml version="1.0" encoding="utf-8"?>\n')
            fh.write(b'<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n')
            ET.ElementTree(root).write(fh, encoding="utf-8", xml_declaration=False)
            fh.write(b"\n")
    logger.info("wrote XDMF index %s (%d frames, N=%d, d=%d)", out, num_frames, n, dim)
    return out


def write_vtu(run_file_path: str | os.PathLike[str], directory: str | os.PathLike[str]) -> list[Path]:
    """Convert a run file to VTK: one ``<stem>_<t>.vtu`` per frame and a ``<stem>.pvd`` time index.

    Each VTU file is an unstructured grid of N vertex cells at
    ``position[t]`` [N, d] in [m] with point data ``velocity`` [N, d]
    [m/s] (both padded with zeros to 3 components for d < 3, as VTK
    expects of points and vectors), ``pressure`` [N] [Pa], ``density`` [N] [kg/m^3] and
    ``particle_type`` [N].  Unlike :func:`write_xdmf` this copies the data.
    Needs meshio (``pip install meshio``).

    Args:
        run_file_path: A run file written by
            :class:`~torchsph.io.runfile.RunFileWriter`.
        directory: Output directory, created if missing.

    Returns:
        The VTU paths in frame order; the ``.pvd`` file (ParaView opens it
        as a time series) is ``directory / (stem + ".pvd")``.

    Raises:
        FileNotFoundError: If the run file does not exist.
        ValueError: If it is not a valid run file.
        ImportError: If meshio is not installed.
    """
    try:
        import meshio
    except ImportError as exc:
        raise ImportError("write_vtu needs meshio: pip install meshio") from exc
    from torchsph.io.runfile import read_run_file

    run = read_run_file(run_file_path)
    stem = Path(run_file_path).stem
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    n, dim = run.num_particles, run.dim
    cells = [("vertex", np.arange(n, dtype=np.int64).reshape(n, 1))]
    paths: list[Path] = []
    for t in range(run.num_frames):
        points = np.zeros((n, 3), dtype=run.position.dtype)
        points[:, :dim] = run.position[t]
        velocity = np.zeros((n, 3), dtype=run.velocity.dtype)
        velocity[:, :dim] = run.velocity[t]
        mesh = meshio.Mesh(points, cells, point_data={
            "velocity": velocity,
            "pressure": np.asarray(run.pressure[t]),
            "density": np.asarray(run.density[t]),
            "particle_type": run.particle_type,
        })
        path = out_dir / f"{stem}_{t:05d}.vtu"
        meshio.write(path, mesh, file_format="vtu")
        paths.append(path)

    collection = ET.Element("VTKFile", type="Collection", version="0.1")
    datasets = ET.SubElement(collection, "Collection")
    for t, path in enumerate(paths):
        ET.SubElement(datasets, "DataSet", timestep=repr(float(run.time[t])), part="0", file=path.name)
    ET.indent(collection, space=" ")
    ET.ElementTree(collection).write(out_dir / f"{stem}.pvd", encoding="utf-8", xml_declaration=True)
    logger.info("wrote %d VTU files and %s.pvd to %s", len(paths), stem, out_dir)
    return paths
