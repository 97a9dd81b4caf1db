"""Solid primitives and their Boolean combinations: membership, volume, distance, walls (SI units, metres).

Primitives
----------
* :class:`Box` - an axis-aligned box ``lo <= x <= hi``;
* :class:`Cylinder` - a circular cylinder with its axis along x, from
  ``origin`` (the centre of the first end face) to ``origin + length e_x``
  (the bar of the scenes: ``origin = 0`` gives ``0 <= x <= length``).

Combinations (a few primitives: notched or stepped specimens)
-------------------------------------------------------------
* :class:`Union` ``(a, b, ...)`` = a | b | ...;
* :class:`Difference` ``(base, cut, ...)`` = base minus every cut, e.g. a box
  minus a thin slab is a notched box. ``a | b`` and ``a - b`` build them.

Every solid answers ``contains(points)`` (closed sets: the boundary is
inside), ``volume``, ``bounds``, ``signed_distance(points)`` (negative
inside; exact for primitives, for combinations the usual CSG min/max, a
lower bound on the true distance that never overestimates it) and
``describe()`` (a canonical text, used as a cache key).

Volumes are exact: the indicator of a combination is expanded into a signed
sum of products of primitive indicators (inclusion-exclusion, ``1_{A|B} =
1_A + 1_B - 1_A 1_B``, ``1_{A-B} = 1_A - 1_A 1_B``), and each product is an
intersection of boxes and coaxial cylinders, whose volume is an x interval
times the area of a disk cut by a rectangle (closed form). Two cylinders on
different axes fall back to a scrambled-Sobol estimate (2^20 points,
relative error ~1e-4), logged.

Walls
-----
For wall contacts the boundary is split into *surfaces*, each with an exact
signed distance ``d`` (positive on the material side) and a unit normal ``n``
pointing into the material (the direction of the wall's push on a sphere):

* ``PLANE``: a face of a material primitive (box face, cylinder end cap);
* ``CYL_IN``: the lateral surface of a material cylinder (material inside);
* ``BOX_OUT`` / ``CYL_OUT``: a cut primitive seen from outside (material
  outside: exact distance to the convex obstacle, so its edges and corners
  push too).

A sphere of radius R at x overlaps a surface by ``R - d`` when positive. A
surface contact counts only if its foot ``x - d n`` lies on the boundary of
the whole solid (:meth:`Solid.wall_contacts`), so the face of a box that is
covered by another part of a union is not a wall. The edges and corners of a
cut (a notch root) push through the exact distance to the cut primitive. Not
modelled: the reflex edges where two material parts of a union meet (a
sphere in the 90-degree wedge around such an edge sees neither face).

Surfaces are rows of a (k, 10) float64 array (:meth:`Solid.surface_rows`)
read by the numba function :func:`surface_distance`, so force kernels take
plain arrays; :func:`surface_distance_numpy` is the vectorised twin.
"""
from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numba
import numpy as np

log = logging.getLogger(__name__)

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")

# surface kinds (column 0 of a surface row)
PLANE, CYL_IN, BOX_OUT, CYL_OUT = 0, 1, 2, 3
SURFACE_COLUMNS = 10
# which columns of each kind are lengths (scaled by :func:`scale_surface_rows`); the rest are directions
_LENGTH_COLUMNS = {PLANE: (1, 2, 3), CYL_IN: (1, 2, 3, 4), BOX_OUT: (1, 2, 3, 4, 5, 6), CYL_OUT: (1, 2, 3, 4, 5)}


def _points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {p.shape}")
    return p


# ---------------------------------------------------------------------- surfaces (numba and numpy)
@numba.njit(**_JIT)
def surface_distance(row, x0, x1, x2):
    """Signed distance (m, > 0 on the material side) and inward unit normal of one surface row at a point.

    Row layouts (column 0 = kind):
      PLANE   [0, px, py, pz, nx, ny, nz, -, -, -]   d = (x - p) . n
      CYL_IN  [1, -, cy, cz, R, -, ...]              axis along x through (cy, cz); d = R - rho
      BOX_OUT [2, lox, loy, loz, hix, hiy, hiz, ...] d = |x - clip(x, lo, hi)| outside, -(depth) inside
      CYL_OUT [3, x0, x1, cy, cz, R, ...]            finite x-cylinder seen from outside
    Returns (d, nx, ny, nz); the normal is arbitrary (+x) where it is undefined (on an axis, at a centre).
    """
    kind = int(row[0])
    if kind == 0:
        nx, ny, nz = row[4], row[5], row[6]
        return (x0 - row[1]) * nx + (x1 - row[2]) * ny + (x2 - row[3]) * nz, nx, ny, nz
    if kind == 1:
        dy = x1 - row[2]
        dz = x2 - row[3]
        rho = math.sqrt(dy * dy + dz * dz)
        if rho > 0.0:
            return row[4] - rho, 0.0, -dy / rho, -dz / rho
        return row[4], 1.0, 0.0, 0.0
    if kind == 2:
        c0 = min(max(x0, row[1]), row[4])
        c1 = min(max(x1, row[2]), row[5])
        c2 = min(max(x2, row[3]), row[6])
        e0, e1, e2 = x0 - c0, x1 - c1, x2 - c2
        d = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if d > 0.0:
            return d, e0 / d, e1 / d, e2 / d
        # inside the obstacle: push out through the nearest face
        best = x0 - row[1]
        nx, ny, nz = -1.0, 0.0, 0.0
        t = row[4] - x0
        if t < best:
            best, nx, ny, nz = t, 1.0, 0.0, 0.0
        t = x1 - row[2]
        if t < best:
            best, nx, ny, nz = t, 0.0, -1.0, 0.0
        t = row[5] - x1
        if t < best:
            best, nx, ny, nz = t, 0.0, 1.0, 0.0
        t = x2 - row[3]
        if t < best:
            best, nx, ny, nz = t, 0.0, 0.0, -1.0
        t = row[6] - x2
        if t < best:
            best, nx, ny, nz = t, 0.0, 0.0, 1.0
        return -best, nx, ny, nz
    # kind == 3: finite cylinder along x, [x0, x1], axis (cy, cz), radius R
    dy = x1 - row[3]
    dz = x2 - row[4]
    rho = math.sqrt(dy * dy + dz * dz)
    uy, uz = (dy / rho, dz / rho) if rho > 0.0 else (1.0, 0.0)
    er = rho - row[5]
    if x0 < row[1]:
        ea, sa = row[1] - x0, -1.0
    elif x0 > row[2]:
        ea, sa = x0 - row[2], 1.0
    else:
        ea, sa = 0.0, 0.0
    if er > 0.0 or ea > 0.0:
        er_p = max(er, 0.0)
        d = math.sqrt(er_p * er_p + ea * ea)
        return d, sa * ea / d, er_p * uy / d, er_p * uz / d
    # inside: nearest of the lateral surface and the two end faces
    best, nx, ny, nz = -er, 0.0, uy, uz
    t = x0 - row[1]
    if t < best:
        best, nx, ny, nz = t, -1.0, 0.0, 0.0
    t = row[2] - x0
    if t < best:
        best, nx, ny, nz = t, 1.0, 0.0, 0.0
    return -best, nx, ny, nz


@numba.njit(**_JIT)
def _surface_distance_many(rows, surf, points, d_out, n_out):
    for k in range(points.shape[0]):
        d, nx, ny, nz = surface_distance(rows[surf[k]], points[k, 0], points[k, 1], points[k, 2])
        d_out[k] = d
        n_out[k, 0] = nx
        n_out[k, 1] = ny
        n_out[k, 2] = nz


def surface_distance_many(rows: np.ndarray, surf: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`surface_distance` of surface ``rows[surf[k]]`` at ``points[k]``: distances (k,), m, normals (k, 3)."""
    points = np.ascontiguousarray(_points(points))
    surf = np.ascontiguousarray(surf, dtype=np.int64)
    d = np.empty(len(points))
    n = np.empty((len(points), 3))
    if len(points):
        _surface_distance_many(np.ascontiguousarray(rows, dtype=float), surf, points, d, n)
    return d, n


@numba.njit(**_JIT)
def _near_surfaces(rows, points, reach, p_out, s_out, d_out, n_out):
    count = 0
    cap = p_out.shape[0]
    for i in range(points.shape[0]):
        for s in range(rows.shape[0]):
            d, nx, ny, nz = surface_distance(rows[s], points[i, 0], points[i, 1], points[i, 2])
            if d < reach[i]:
                if count < cap:
                    p_out[count] = i
                    s_out[count] = s
                    d_out[count] = d
                    n_out[count, 0] = nx
                    n_out[count, 1] = ny
                    n_out[count, 2] = nz
                count += 1
    return count


def near_surfaces(rows: np.ndarray, points: np.ndarray, reach: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (point, surface) with signed distance d < reach[point], sorted by point then surface.

    Returns point_index (k,) int64, surface_index (k,) int64, d (k,) m, inward normal (k, 3).
    No boundary test (see :meth:`Solid.wall_contacts`).
    """
    cap = max(16, 2 * len(points))
    while True:
        p = np.empty(cap, np.int64)
        s = np.empty(cap, np.int64)
        d = np.empty(cap)
        n = np.empty((cap, 3))
        count = _near_surfaces(rows, points, reach, p, s, d, n) if len(points) and len(rows) else 0
        if count <= cap:
            return p[:count], s[:count], d[:count], n[:count]
        cap = count


def surface_distance_numpy(row: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised numpy twin of :func:`surface_distance` for one surface row: (d (n,), normal (n, 3))."""
    x = _points(points)
    kind = int(row[0])
    n = np.zeros_like(x)
    if kind == PLANE:
        nv = row[4:7]
        return (x - row[1:4]) @ nv, np.broadcast_to(nv, x.shape).copy()
    if kind == CYL_IN:
        dyz = x[:, 1:] - row[2:4]
        rho = np.linalg.norm(dyz, axis=1)
        safe = np.where(rho > 0, rho, 1.0)
        n[:, 1:] = -dyz / safe[:, None]
        n[rho == 0] = (1.0, 0.0, 0.0)
        return row[4] - rho, n
    if kind == BOX_OUT:
        lo, hi = row[1:4], row[4:7]
        e = x - np.clip(x, lo, hi)
        d = np.linalg.norm(e, axis=1)
        out = d > 0
        n[out] = e[out] / d[out, None]
        depth = np.concatenate([x - lo, hi - x], axis=1)       # faces -x, -y, -z, +x, +y, +z
        face = np.argmin(depth, axis=1)
        inside = ~out
        normals = np.array([[-1, 0, 0], [0, -1, 0], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
        n[inside] = normals[face[inside]]
        return np.where(out, d, -depth[np.arange(len(x)), face]), n
    if kind == CYL_OUT:
        dyz = x[:, 1:] - row[3:5]
        rho = np.linalg.norm(dyz, axis=1)
        u = np.where(rho[:, None] > 0, dyz / np.where(rho > 0, rho, 1.0)[:, None], np.array([1.0, 0.0]))
        er = rho - row[5]
        sa = np.where(x[:, 0] < row[1], -1.0, np.where(x[:, 0] > row[2], 1.0, 0.0))
        ea = np.maximum(np.maximum(row[1] - x[:, 0], x[:, 0] - row[2]), 0.0)
        er_p = np.maximum(er, 0.0)
        d_out = np.hypot(er_p, ea)
        out = d_out > 0
        n[out, 0] = sa[out] * ea[out] / d_out[out]
        n[out, 1:] = er_p[out, None] * u[out] / d_out[out, None]
        depth = np.stack([-er, x[:, 0] - row[1], row[2] - x[:, 0]], axis=1)
        face = np.argmin(depth, axis=1)
        inside = ~out
        ni = np.zeros((len(x), 3))
        ni[:, 1:] = u
        ni[face == 1] = (-1.0, 0.0, 0.0)
        ni[face == 2] = (1.0, 0.0, 0.0)
        n[inside] = ni[inside]
        return np.where(out, d_out, -depth[np.arange(len(x)), face]), n
    raise ValueError(f"unknown surface kind {kind}")


def scale_surface_rows(rows: np.ndarray, factor: float) -> np.ndarray:
    """Surface rows for coordinates multiplied by ``factor`` (lengths scaled, directions kept)."""
    out = np.array(rows, dtype=float, copy=True)
    for k in range(len(out)):
        cols = list(_LENGTH_COLUMNS[int(out[k, 0])])
        out[k, cols] *= factor
    return out


# ---------------------------------------------------------------------- solids
class Solid(ABC):
    """A closed region of space (SI units). Combine with ``|`` (union) and ``-`` (difference)."""

    @abstractmethod
    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: the points (n, 3), m, that lie in the solid (boundary included)."""

    @abstractmethod
    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(n,) signed distance to the boundary, m: negative inside, positive outside.

        Exact for primitives; for combinations the CSG min/max, whose absolute
        value never exceeds the true distance.
        """

    @property
    @abstractmethod
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo (3,), hi (3,)), m."""

    @abstractmethod
    def describe(self) -> str:
        """Canonical text of the solid (exact float reprs): equal solids give equal texts."""

    @abstractmethod
    def _leaves(self) -> list[tuple["_Primitive", int]]:
        """Primitives with their sense: +1 material, -1 cut (a Difference's cuts flip their subtree)."""

    @abstractmethod
    def _terms(self) -> dict[frozenset, int]:
        """Indicator as a signed sum of products of leaf indicators {leaf-index set: coefficient}."""

    # -- derived
    @property
    def volume(self) -> float:
        """Volume, m^3 (exact; see the module docstring for the one estimated case)."""
        leaves = [p for p, _ in self._leaves()]
        total = 0.0
        for idx, coef in self._terms().items():
            v = _intersection_volume([leaves[i] for i in sorted(idx)])
            if v is None:
                return self._volume_estimate()
            total += coef * v
        return float(total)

    def _volume_estimate(self, m: int = 20) -> float:
        from scipy.stats import qmc

        lo, hi = self.bounds
        pts = qmc.Sobol(d=3, scramble=True, seed=0).random_base2(m)
        inside = 0
        for chunk in np.array_split(pts, 16):
            inside += int(np.count_nonzero(self.contains(lo + chunk * (hi - lo))))
        v = float(np.prod(hi - lo) * inside / len(pts))
        log.info("volume of %s estimated by 2^%d Sobol points: %.6g m^3", self.describe(), m, v)
        return v

    def surface_rows(self) -> np.ndarray:
        """(k, 10) float64 rows of the wall surfaces of every primitive (see :func:`surface_distance`)."""
        rows = [r for prim, sense in self._leaves() for r in prim._surfaces(sense)]
        return np.array(rows, dtype=float).reshape(-1, SURFACE_COLUMNS)

    def wall_contacts(self, points: np.ndarray, reach: np.ndarray | float,
                      rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Wall surfaces within ``reach`` of each point whose foot lies on this solid's boundary.

        Parameters
        ----------
        points : (n, 3) m, typically sphere centres
        reach : (n,) or scalar, m; a surface is reported when its signed
            distance d < reach (a sphere of radius R touches it when d < R)
        rows : surface rows (default :meth:`surface_rows`)

        Returns
        -------
        point_index (k,) int64, surface_index (k,) int64, d (k,) m, normal (k, 3),
        sorted by point then surface. The foot ``x - d n`` must have material
        on the ``+n`` side and none on the ``-n`` side (tested at +-1e-9 of the
        bounding-box size), which drops faces covered by other parts.
        """
        x = np.ascontiguousarray(_points(points))
        rows = np.ascontiguousarray(self.surface_rows() if rows is None else rows, dtype=float)
        reach = np.ascontiguousarray(np.broadcast_to(np.asarray(reach, dtype=float), (len(x),)))
        lo, hi = self.bounds
        eps = 1e-9 * float(np.max(hi - lo))
        pidx, sidx, d, n = near_surfaces(rows, x, reach)
        foot = x[pidx] - d[:, None] * n
        ok = self.contains(foot + eps * n) & ~self.contains(foot - eps * n)
        return pidx[ok], sidx[ok], d[ok], n[ok]

    def __or__(self, other: "Solid") -> "Union":
        return Union(self, other)

    def __sub__(self, other: "Solid") -> "Difference":
        return Difference(self, other)


class _Primitive(Solid):
    def _leaves(self):
        return [(self, 1)]

    def _terms(self):
        return {frozenset([0]): 1}

    @abstractmethod
    def _surfaces(self, sense: int) -> list[list[float]]:
        """Surface rows of this primitive as material (sense +1) or as a cut (sense -1)."""


def _vec3(name: str, v) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return tuple(float(t) for t in a)


@dataclass(frozen=True)
class Box(_Primitive):
    """Axis-aligned box ``lo <= x <= hi`` (m)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = _vec3("lo", self.lo), _vec3("hi", self.hi)
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"Box needs hi > lo on every axis, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def contains(self, points):
        x = _points(points)
        return np.all((x >= self.lo) & (x <= self.hi), axis=1)

    def signed_distance(self, points):
        d, _ = surface_distance_numpy(self._surfaces(-1)[0], _points(points))
        return d

    @property
    def bounds(self):
        return np.array(self.lo), np.array(self.hi)

    def describe(self):
        return f"Box(lo={self.lo!r},hi={self.hi!r})"

    def _surfaces(self, sense):
        if sense < 0:
            return [[BOX_OUT, *self.lo, *self.hi, 0.0, 0.0, 0.0]]
        rows = []
        for k in range(3):
            e = [0.0, 0.0, 0.0]
            e[k] = 1.0
            p_lo = [0.0, 0.0, 0.0]
            p_lo[k] = self.lo[k]
            p_hi = [0.0, 0.0, 0.0]
            p_hi[k] = self.hi[k]
            rows.append([PLANE, *p_lo, *e, 0.0, 0.0, 0.0])
            rows.append([PLANE, *p_hi, *[-t for t in e], 0.0, 0.0, 0.0])
        return rows


@dataclass(frozen=True)
class Cylinder(_Primitive):
    """Circular cylinder along x: ``origin_x <= x <= origin_x + length``, ``|(y, z) - origin_yz| <= diameter/2`` (m).

    ``origin`` is the centre of the first end face; ``origin = 0`` is the bar of the scenes.
    """

    length: float
    diameter: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.length) and self.length > 0 and np.isfinite(self.diameter) and self.diameter > 0):
            raise ValueError(f"Cylinder needs length > 0 and diameter > 0, got {self.length!r}, {self.diameter!r}")
        object.__setattr__(self, "length", float(self.length))
        object.__setattr__(self, "diameter", float(self.diameter))
        object.__setattr__(self, "origin", _vec3("origin", self.origin))

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    @property
    def x_range(self) -> tuple[float, float]:
        return self.origin[0], self.origin[0] + self.length

    def contains(self, points):
        x = _points(points)
        x0, x1 = self.x_range
        rho2 = (x[:, 1] - self.origin[1]) ** 2 + (x[:, 2] - self.origin[2]) ** 2
        return (x[:, 0] >= x0) & (x[:, 0] <= x1) & (rho2 <= self.radius**2)

    def signed_distance(self, points):
        d, _ = surface_distance_numpy(self._surfaces(-1)[0], _points(points))
        return d

    @property
    def bounds(self):
        x0, x1 = self.x_range
        R = self.radius
        return (np.array([x0, self.origin[1] - R, self.origin[2] - R]),
                np.array([x1, self.origin[1] + R, self.origin[2] + R]))

    def describe(self):
        return f"Cylinder(length={self.length!r},diameter={self.diameter!r},origin={self.origin!r})"

    def _surfaces(self, sense):
        x0, x1 = self.x_range
        _, cy, cz = self.origin
        if sense < 0:
            return [[CYL_OUT, x0, x1, cy, cz, self.radius, 0.0, 0.0, 0.0, 0.0]]
        return [[PLANE, x0, cy, cz, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                [PLANE, x1, cy, cz, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                [CYL_IN, 0.0, cy, cz, self.radius, 0.0, 0.0, 0.0, 0.0, 0.0]]


class _Composite(Solid):
    parts: tuple[Solid, ...]

    def _leaves(self):
        return [leaf for p in self.parts for leaf in p._leaves()]

    def _part_terms(self) -> list[dict[frozenset, int]]:
        out, offset = [], 0
        for p in self.parts:
            out.append({frozenset(i + offset for i in k): c for k, c in p._terms().items()})
            offset += len(p._leaves())
        return out

    def __eq__(self, other):
        return type(self) is type(other) and self.parts == other.parts

    def __hash__(self):
        return hash((type(self).__name__, self.parts))

    def __repr__(self):
        return self.describe()


def _mul(a: dict[frozenset, int], b: dict[frozenset, int]) -> dict[frozenset, int]:
    out: dict[frozenset, int] = {}
    for ka, ca in a.items():
        for kb, cb in b.items():
            k = ka | kb
            out[k] = out.get(k, 0) + ca * cb
    return {k: c for k, c in out.items() if c}


def _add(a: dict[frozenset, int], b: dict[frozenset, int], sign: int = 1) -> dict[frozenset, int]:
    out = dict(a)
    for k, c in b.items():
        out[k] = out.get(k, 0) + sign * c
    return {k: c for k, c in out.items() if c}


class Union(_Composite):
    """Union of solids: a point is inside if it is inside any part."""

    def __init__(self, *parts: Solid):
        if len(parts) < 1 or not all(isinstance(p, Solid) for p in parts):
            raise ValueError("Union needs one or more Solid parts")
        self.parts = tuple(parts)

    def contains(self, points):
        x = _points(points)
        out = np.zeros(len(x), dtype=bool)
        for p in self.parts:
            out |= p.contains(x)
        return out

    def signed_distance(self, points):
        x = _points(points)
        return np.min([p.signed_distance(x) for p in self.parts], axis=0)

    @property
    def bounds(self):
        b = [p.bounds for p in self.parts]
        return np.min([lo for lo, _ in b], axis=0), np.max([hi for _, hi in b], axis=0)

    def describe(self):
        return "Union(" + ",".join(p.describe() for p in self.parts) + ")"

    def _terms(self):
        # 1 - prod(1 - 1_p)
        pt = self._part_terms()
        comp = {frozenset(): 1}
        for t in pt:
            comp = _mul(comp, _add({frozenset(): 1}, t, -1))
        return _add({frozenset(): 1}, comp, -1)


class Difference(_Composite):
    """``base`` minus every ``cut`` (e.g. a notch: a box minus a thin slab). The cut faces are walls too."""

    def __init__(self, base: Solid, *cuts: Solid):
        if not isinstance(base, Solid) or len(cuts) < 1 or not all(isinstance(c, Solid) for c in cuts):
            raise ValueError("Difference needs a Solid base and one or more Solid cuts")
        self.parts = (base, *cuts)

    @property
    def base(self) -> Solid:
        return self.parts[0]

    @property
    def cuts(self) -> tuple[Solid, ...]:
        return self.parts[1:]

    def _leaves(self):
        out = list(self.base._leaves())
        for c in self.cuts:
            out += [(p, -s) for p, s in c._leaves()]
        return out

    def contains(self, points):
        x = _points(points)
        out = self.base.contains(x)
        for c in self.cuts:
            # closed set: a point on a cut's boundary stays (the boundary of the difference)
            out &= ~c.contains(x) | (c.signed_distance(x) >= 0.0)
        return out

    def signed_distance(self, points):
        x = _points(points)
        d = self.base.signed_distance(x)
        for c in self.cuts:
            d = np.maximum(d, -c.signed_distance(x))
        return d

    @property
    def bounds(self):
        return self.base.bounds

    def describe(self):
        return "Difference(" + ",".join(p.describe() for p in self.parts) + ")"

    def _terms(self):
        # 1_base * prod(1 - 1_cut)
        pt = self._part_terms()
        out = pt[0]
        for t in pt[1:]:
            out = _mul(out, _add({frozenset(): 1}, t, -1))
        return out


# ---------------------------------------------------------------------- exact intersection volumes
def _antideriv_sqrt(y: float, R: float) -> float:
    """Integral of sqrt(R^2 - y^2) dy from 0 to y, |y| <= R."""
    y = min(max(y, -R), R)
    return 0.5 * (y * math.sqrt(max(R * R - y * y, 0.0)) + R * R * math.asin(y / R))


def disk_rectangle_area(R: float, y1: float, y2: float, z1: float, z2: float) -> float:
    """Area of the disk |(y, z)| <= R (centred at the origin) inside the rectangle [y1, y2] x [z1, z2], m^2."""
    a, b = max(y1, -R), min(y2, R)
    if b <= a or z2 <= z1:
        return 0.0
    breaks = {a, b}
    for z in (z1, z2):
        if abs(z) < R:
            yb = math.sqrt(R * R - z * z)
            breaks.update(t for t in (-yb, yb) if a < t < b)
    pts = sorted(breaks)
    area = 0.0
    for lo, hi in zip(pts[:-1], pts[1:]):
        mid = 0.5 * (lo + hi)
        h = math.sqrt(max(R * R - mid * mid, 0.0))
        up_const, lo_const = z2 < h, z1 > -h
        if min(z2, h) - max(z1, -h) <= 0.0:
            continue
        integ_h = _antideriv_sqrt(hi, R) - _antideriv_sqrt(lo, R)
        upper = z2 * (hi - lo) if up_const else integ_h
        lower = z1 * (hi - lo) if lo_const else -integ_h
        area += upper - lower
    return area


def _intersection_volume(prims: list[_Primitive]) -> float | None:
    """Volume of the intersection of boxes and coaxial x-cylinders, m^3; None when not closed-form."""
    lo = np.full(3, -np.inf)
    hi = np.full(3, np.inf)
    cyls = [p for p in prims if isinstance(p, Cylinder)]
    if len(cyls) + sum(isinstance(p, Box) for p in prims) != len(prims) or not prims:
        return None
    for p in prims:
        plo, phi = p.bounds
        if isinstance(p, Box):
            lo, hi = np.maximum(lo, plo), np.minimum(hi, phi)
        else:
            lo[0], hi[0] = max(lo[0], plo[0]), min(hi[0], phi[0])
    if not cyls:
        return float(np.prod(np.maximum(hi - lo, 0.0)))
    if any(c.origin[1:] != cyls[0].origin[1:] for c in cyls):
        return None
    length = max(hi[0] - lo[0], 0.0)
    if length == 0.0:
        return 0.0
    R = min(c.radius for c in cyls)
    cy, cz = cyls[0].origin[1], cyls[0].origin[2]
    return length * disk_rectangle_area(R, lo[1] - cy, hi[1] - cy, lo[2] - cz, hi[2] - cz)
