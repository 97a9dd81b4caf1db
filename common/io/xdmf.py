"""XDMF views of the 3D field snapshots, for ParaView and meshio.

``<role>.xdmf`` is a small XML index (XDMF 3) of a results file's ``fields/*``: a temporal
collection with one uniform grid per snapshot, each with its time, a topology with connectivity,
the geometry ``fields/x`` (the reference positions) and the point fields of that snapshot. The
particles are a ``Polyvertex`` topology (one vertex cell each); the CNEM nodes carry their
tetrahedra: ``fields/cells`` if the file holds them, else the ones the CNEM builds from its nodes,
computed here from ``fields/x`` (:func:`delaunay_cells`: scipy's Delaunay tetrahedra, a
``notched-box``'s slots carved out).

meshio's ``xdmf.TimeSeriesReader`` and ParaView's Xdmf3 readers need each grid's data to be whole
HDF5 datasets (no HyperSlab views), while ``fields/u`` holds all snapshots in one (n_f, N, 3)
dataset. The per-snapshot datasets therefore live in a sidecar ``<role>.xdmf.h5``: HDF5 virtual
datasets mapping snapshot i onto row i of the results file's dataset (no copy of the data; the
sidecar holds only the mappings and the connectivity; a source that cannot be opened reads as
NaN: the readers open the results file plainly, as a finished or repaired run leaves it). Point fields: ``displacement`` (``fields/u``), ``velocity`` (``fields/v``), and any other
``fields/<name>`` of shape (n_f, N) or (n_f, N, 3) under its own name (the DEM's ``damage``, a
``rotation``); a static ``fields/<name>`` of shape (N,) or (N, 3) (a particle ``radius``) is on
every grid. Open ``<run>/<role>.xdmf`` in ParaView (Xdmf3 reader), "Warp By Vector" on displacement
shows the deformation.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import h5py
import numpy as np

from common.io.dataset_units import units_of
from common.io.results import read_results

log = logging.getLogger(__name__)

NAMES = {"u": "displacement", "v": "velocity"}  # fields/<key> -> the attribute's name
ROLES = ("dem", "cnem")


def _fields(data: dict, n: int) -> tuple[list[tuple[str, str, tuple]], list[tuple[str, str, tuple]]]:
    """(attribute name, dataset, per-point shape) of the snapshot fields (``fields/<name>`` of shape
    (n_f, N) or (n_f, N, 3)) and of the static point fields ((N,) or (N, 3), besides x); u, v first."""
    steps, static = [], []
    for key, value in data.items():
        if not key.startswith("fields/") or key in ("fields/x", "fields/time", "fields/cells"):
            continue
        shape, name = np.shape(value), key[len("fields/"):]
        if not np.issubdtype(np.asarray(value).dtype, np.number):
            continue
        if len(shape) in (2, 3) and shape[1] == n and shape[2:] in ((), (3,)):
            steps.append((NAMES.get(name, name), key, shape[1:]))
        elif len(shape) in (1, 2) and shape[0] == n and shape[1:] in ((), (3,)):
            static.append((name, key, shape))
    order = {"u": 0, "v": 1}
    steps.sort(key=lambda f: (order.get(f[1][len("fields/"):], 2), f[0]))
    return steps, sorted(static)


def delaunay_cells(x: np.ndarray, scene_text: str | None = None) -> np.ndarray:
    """(m, 4) int64 tetrahedra of the nodes ``x`` (N, 3), m, as the CNEM builds them: scipy's Delaunay
    tetrahedra, positively oriented, qhull's flat slivers on planar faces dropped
    (:class:`~common.numerics.nn3d.Triangulation`); for a ``notched-box`` scene those whose centroid
    lies in a slot are dropped first (the hull fills the slots)."""
    from scipy.spatial import Delaunay

    from common.errors import SolverError
    from common.numerics.nn3d import Triangulation

    cells = np.asarray(Delaunay(x).simplices, dtype=np.int64)
    g = _geometry(scene_text)
    if g is not None and g.kind == "notched-box":
        c = x[cells].mean(axis=1)
        slot = np.abs(c[:, 0] - g.notch_x) < g.notch_width / 2
        depth = c[:, 2] > g.height / 2 - g.notch_depth
        if g.notch_sides == "both":
            depth |= c[:, 2] < -g.height / 2 + g.notch_depth
        cells = cells[~(slot & depth)]
    try:
        return np.asarray(Triangulation(x, simplices=cells).tets, dtype=np.int64)
    except SolverError as exc:  # degenerate tetrahedra inside: shown as they are, oriented
        log.warning("tetrahedra of the CNEM nodes: %s", exc)
        p = x[cells]
        neg = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) < 0
        cells[neg] = cells[neg][:, [0, 1, 3, 2]]
        return cells


def _geometry(scene_text: str | None):
    if not scene_text:
        return None
    try:
        from common.io.scene import loads_scene

        return loads_scene(scene_text).geometry
    except Exception:  # an unreadable scene only costs the slot's carving
        return None


def _item(dims: tuple, ref: str, dtype: np.dtype) -> str:
    kind = "Int" if np.issubdtype(dtype, np.integer) else "Float"
    return (f'<DataItem Dimensions="{" ".join(map(str, dims))}" NumberType="{kind}" '
            f'Precision="{np.dtype(dtype).itemsize}" Format="HDF">{ref}</DataItem>')


def _attribute(name: str, dims: tuple, ref: str, dtype: np.dtype = np.dtype("f8")) -> str:
    kind = "Vector" if len(dims) == 2 else "Scalar"
    return (f'      <Attribute Name={quoteattr(name)} AttributeType="{kind}" Center="Node">\n'
            f'        {_item(dims, ref, dtype)}\n      </Attribute>')


def write_xdmf(h5_path: Path, out_path: Path | None = None) -> Path | None:
    """Write ``<role>.xdmf`` and its sidecar ``<role>.xdmf.h5`` beside a 3D results file (the
    sidecar beside ``out_path`` if given); None when the file holds no 3D fields."""
    h5_path = Path(h5_path)
    data = read_results(h5_path)
    x, times = data.get("fields/x"), data.get("fields/time")
    if x is None or times is None or x.ndim != 2 or x.shape[1] != 3:
        return None
    n = x.shape[0]
    steps, static = _fields(data, n)
    if not steps:
        return None
    # the snapshots whose every field is there (a killed writer's series can differ by a row)
    nf = min([len(times)] + [np.shape(data[key])[0] for _, key, _ in steps])
    out = Path(out_path) if out_path is not None else h5_path.with_suffix(".xdmf")
    side = out.with_name(out.name + ".h5")
    src = Path(os.path.relpath(h5_path.resolve(), out.resolve().parent)).as_posix()  # as the readers resolve it

    cells = data.get("fields/cells")
    with h5py.File(side, "w") as f:
        if cells is not None and np.ndim(cells) == 2 and np.shape(cells)[1] == 4:  # the engine's own
            kind, per, ref, cells = "Tetrahedron", "", f"{src}:/fields/cells", np.asarray(cells)
        else:
            if data["attrs"].get("role") == "cnem":
                cells, kind, per = delaunay_cells(x, data["attrs"].get("scene")), "Tetrahedron", ""
            else:
                cells, kind, per = np.arange(n, dtype=np.int64).reshape(n, 1), "Polyvertex", ' NodesPerElement="1"'
            f.create_dataset("topology", data=cells).attrs["units"] = ""  # node indices
            ref = f"{side.name}:/topology"
        for name, key, shape in steps:  # snapshot i of fields/<name>: row i of the results' dataset
            source = h5py.VirtualSource(src, "/" + key, shape=(nf, *shape), dtype="f8")
            for i in range(nf):
                layout = h5py.VirtualLayout(shape=shape, dtype="f8")
                layout[...] = source[i]
                vds = f.create_virtual_dataset(f"{key}/{i}", layout, fillvalue=np.nan)
                unit = units_of(key, 3)  # XDMF is written for 3D runs
                if unit is not None:
                    vds.attrs["units"] = unit
    topo = (f'<Topology TopologyType="{kind}" NumberOfElements="{len(cells)}"{per}>\n'
            f'        {_item(cells.shape, ref, cells.dtype)}\n      </Topology>')
    grids = []
    for i in range(nf):
        attrs = [_attribute(name, shape, f"{side.name}:/{key}/{i}") for name, key, shape in steps]
        attrs += [_attribute(name, shape, f"{src}:/{key}", data[key].dtype) for name, key, shape in static]
        grids.append(f'''    <Grid Name="step{i}" GridType="Uniform">
      <Time Value="{float(times[i]):.17g}"/>
      {topo}
      <Geometry GeometryType="XYZ">
        {_item(x.shape, f"{src}:/fields/x", x.dtype)}
      </Geometry>
{chr(10).join(attrs)}
    </Grid>''')
    text = f'''<?xml version="1.0" ?>
<Xdmf Version="3.0">
  <Domain>
  <Grid Name={quoteattr(h5_path.stem)} GridType="Collection" CollectionType="Temporal">
{chr(10).join(grids)}
  </Grid>
  </Domain>
</Xdmf>
'''
    out.write_text(text)
    return out


def write_run_xdmf(run_dir: Path) -> list[Path]:
    """``<role>.xdmf`` (and its sidecar) for each solver file of a run folder holding 3D fields."""
    run_dir = Path(run_dir)
    written = (write_xdmf(run_dir / f"{role}.h5") for role in ROLES if (run_dir / f"{role}.h5").is_file())
    return [p for p in written if p is not None]
