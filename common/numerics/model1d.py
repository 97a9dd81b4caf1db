"""A 1D model (particle chain or lumped bar) as a coupling participant.

:class:`Model1D` wraps a :class:`~common.numerics.spring1d.Spring1D` with what
the participant loop needs: the bridging-zone description, initial conditions
and loads from the scene, check points, energies per region. The chain
(``dem_solver.chain1d``) and the bar (``cnem_solver.bar1d``) only differ in
their node spacing, masses and springs. ``scene`` arguments are the run's
:class:`common.io.scene.Scene`, read by attribute: the numerics import no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import SceneError
from common.numerics.sampling import energy_sample
from common.numerics.spring1d import Spring1D
from common.numerics.weights import zones_weight

_TOL = 1e-9  # relative position tolerance for "on the zone boundary"


def _pure_parts(scene, z) -> tuple[tuple[float, float], tuple[float, float]]:
    """The pure CNEM and pure DEM parts [x0, x1] on either side of zone ``z`` (up to the next zone or the
    body's end), m."""
    L = scene.geometry.length
    ends = sorted({0.0, L} | {v for o in scene.zones if o is not z for v in (o.b0, o.b1)})
    before = max([e for e in ends if e <= z.b0 + 1e-12 * L], default=0.0)
    after = min([e for e in ends if e >= z.b1 - 1e-12 * L], default=L)
    left, right = (before, z.b0), (z.b1, after)
    return (left, right) if z.dem_side > 0 else (right, left)


def default_checkpoints(scene) -> list[tuple[str, str, float]]:
    """The paper's four check points (name, model, x), placed by the regions of the scene.

    About the first bridging zone: in the pure CNEM part at a third of it from the body's end; in
    the zone at its middle (one for each model); in the pure DEM part at a quarter of it from the
    zone. For reference runs the same x are used (the zones of the coupled scene are where they
    would be).
    """
    z = scene.zones[0] if scene.zones else None
    if z is None:  # a reference run whose regions leave no zone: the classic layout's x
        from common.numerics.weights import Zone
        z = Zone(*scene.bridge, 1)
    (c0, c1), (d0, d1) = _pure_parts(scene, z) if scene.zones else ((0.0, z.b0), (z.b1, scene.geometry.length))
    mid = 0.5 * (z.b0 + z.b1)
    if z.dem_side > 0:
        xc, xd = c0 + (c1 - c0) / 3.0, d0 + 0.25 * (d1 - d0)
    else:
        xc, xd = c1 - (c1 - c0) / 3.0, d1 - 0.25 * (d1 - d0)
    return [("CnemCheckPoint", "cnem", xc), ("OverlapCnemCheckPoint", "cnem", mid),
            ("OverlapDemCheckPoint", "dem", mid), ("DemCheckPoint", "dem", xd)]


def default_packet_center(scene) -> float:
    """``load.center = "auto"``: 60 % along the pure DEM part of the scene's (first) DEM region, m."""
    L, L_B = scene.geometry.length, scene.coupling.L_B
    a, b = scene.dem_regions[0]  # the first DEM region's pure part
    lo, hi = (a + L_B if a > 0 else 0.0), (b - L_B if b < L else L)
    return lo + 0.6 * (hi - lo)


def packet_parameters(scene) -> tuple[float, float, float, float]:
    """(k, x0, width, amplitude) of the scene's wave packet (SI)."""
    ld = scene.load
    k = 2 * math.pi / ld.wavelength if ld.wavelength is not None else ld.kh / scene.cnem.h
    x0 = ld.center if ld.center is not None else default_packet_center(scene)
    width = ld.width if ld.width is not None else 2 * math.pi / k  # kh = 0 requires a width (scene check)
    return k, x0, width, ld.magnitude


def chain_dispersion(k: float, spacing: float, c: float) -> tuple[float, float]:
    """(omega, group velocity) of a lumped 1D chain of spacing ``spacing``, bar speed c (paper eqs. 7, 14)."""
    omega = 2 * c / spacing * abs(math.sin(k * spacing / 2))
    vg = c * math.cos(k * spacing / 2)
    return omega, vg


def packet_state(x: np.ndarray, k: float, xc: float, width: float, amp: float, direction: int, spacing: float,
                 c: float, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Displacement (m) and velocity (m/s) of a Gaussian packet travelling in ``direction`` on a lumped chain.

    u = amp exp(-((x - xc - d v_gr t)/width)^2) cos(k (x - xc) - d omega t) at t = 0. With ``dt`` the
    velocity is the one velocity Verlet carries for that travelling wave, v_0 = (U(dt) - U(-dt)) / (2 dt)
    with the time-discrete omega and v_gr (paper eqs. 22-24): a packet started with the continuous-time
    velocity would shed a backward wave of relative amplitude ~ (omega dt)^2 / 8.
    """
    omega, vg = chain_dispersion(k, spacing, c)
    if dt is not None:
        s = 0.5 * dt * omega
        if s >= 1.0:
            raise SceneError("time.dt", dt, f"small enough to carry the packet (omega dt / 2 = {s:.3g} >= 1)")
        big_omega = 2.0 / dt * math.asin(s)
        vg = vg / math.sqrt(1.0 - s * s)
        d = direction

        def U(t):
            return amp * np.exp(-(((x - xc - d * vg * t) / width) ** 2)) * np.cos(k * (x - xc) - d * big_omega * t)

        return U(0.0), (U(dt) - U(-dt)) / (2.0 * dt)
    d = direction
    env = amp * np.exp(-(((x - xc) / width) ** 2))
    denv = env * (-2.0 * (x - xc) / width**2)
    u = env * np.cos(k * (x - xc))
    v = -d * vg * denv * np.cos(k * (x - xc)) + d * omega * env * np.sin(k * (x - xc))
    return u, v


@dataclass
class Model1D:
    """One 1D participant. ``sys`` is the integrated system; arrays are per node unless noted."""

    role: str
    scene: Any  # the run's scene (common.io.scene.Scene: numerics import no I/O, so duck-typed)
    sys: Spring1D
    spacing: float  # m
    bridge_dofs: np.ndarray  # int, nodes whose interpolation support meets the bridging zone
    node_overlap: np.ndarray  # bool, node inside the bridging zone
    spring_overlap: np.ndarray  # bool (n-1,), spring midpoint inside the zone
    checkpoints: list[tuple[str, int, float]]  # (name, node index, x)
    free_end: int | None
    packet: tuple | None = None  # (k, xc, width, amp, direction) when the load is a packet
    node_weight: np.ndarray | None = None  # (n,) the model's weight at the nodes (1 uncoupled)

    # ---------------------------------------------------------------- engine protocol
    @property
    def n_dofs(self) -> int:
        return self.sys.x.size

    def critical_dt(self) -> float:
        return self.sys.critical_dt()

    def bridge_description(self) -> dict:
        """What the interface needs once: dof ids, positions (nb, 1) m, weighted masses (nb,) kg, their
        weights (nb,), the zone [b0, b1] m, and the critical time step s."""
        d = self.bridge_dofs
        out = {"ids": d.astype(np.int64), "positions": self.sys.x[d].reshape(-1, 1).copy(),
               "masses": self.sys.mass[d].copy(), "dt_crit": self.critical_dt(), "spacing": self.spacing}
        if self.node_weight is not None:
            out["weights"] = self.node_weight[d].copy()
        return out

    def energy_scale(self) -> float:
        """A scale of the energy this model can hold, J (for blow-up detection): the initial
        kinetic + elastic energy plus, for a step load, F^2 L / (E A) (twice the static work)."""
        s = self.sys
        e0 = float(s.kinetic_per_node().sum() + s.internal_per_spring().sum())
        ld, sc = self.scene.load, self.scene
        if ld.kind == "step":
            e0 += ld.magnitude**2 * sc.geometry.length / (sc.material.E * sc.geometry.area)
        return e0

    def start(self, dt: float) -> None:
        """Fix dt; a packet's initial velocity is made exact for the time-discrete scheme (packet_state)."""
        if self.packet is not None:
            _, v = packet_state(self.sys.x, *self.packet, self.spacing, self.scene.material.bar_speed, dt)
            v[self.node_overlap] = 0.0  # the zone starts at rest (the scene keeps the packet clear of it)
            v[self.sys.fixed] = 0.0
            self.sys.v[:] = v
        self.sys.start(dt)

    def predict(self, record: bool = False) -> np.ndarray:
        """Predicted velocities v* on the bridge dofs (nb, 1), m/s (``record`` changes nothing)."""
        return self.sys.predict()[self.bridge_dofs].reshape(-1, 1)

    def correct(self, g: np.ndarray | None) -> None:
        """Apply the coupling acceleration g (nb, 1) m/s^2 (None: uncoupled step)."""
        if g is None:
            self.sys.correct(None, None)
        else:
            self.sys.correct(self.bridge_dofs, np.asarray(g, dtype=float).reshape(-1))

    # ---------------------------------------------------------------- restart
    def save_state(self) -> dict:
        """Everything the next steps depend on (checkpoint / restart): u, v, the accelerations a* and
        the coupling g of the next half-kick, the load at t, t (s), the step and the external work (J)."""
        s = self.sys
        return {"u": s.u.copy(), "v": s.v.copy(), "a": s.a.copy(), "g": s.g.copy(), "f_ext": s.f_ext.copy(),
                "t": float(s.t), "step": int(s.step), "external_work": float(s.external_work)}

    def load_state(self, state: dict) -> None:
        """Put back a :meth:`save_state` (after ``start``, on a model built from the same scene)."""
        s = self.sys
        for k in ("u", "v", "a", "g", "f_ext"):
            a = np.asarray(state[k], dtype=float)
            if a.shape != s.u.shape:
                raise ValueError(f"{self.role}: state {k} has shape {a.shape}, the model {s.u.shape}")
            setattr(s, k, a.copy())
        s.t, s.step, s.external_work = float(state["t"]), int(state["step"]), float(state["external_work"])

    # ---------------------------------------------------------------- diagnostics
    def sample(self) -> dict:
        """Energies (J), check-point velocity/displacement, free-end displacement."""
        s = self.sys
        ke = s.kinetic_per_node()
        ie = s.internal_per_spring()
        idx = np.array([c[1] for c in self.checkpoints], dtype=int)
        out = energy_sample(s.t, s.step, ke.sum(), ie.sum(), s.external_work,
                            ke[self.node_overlap].sum() + ie[self.spring_overlap].sum(),
                            s.v[idx].copy(), s.u[idx].copy())
        if self.free_end is not None:
            out["free_end/displacement"] = float(s.u[self.free_end])
        return out

    def field_positions(self) -> np.ndarray:
        """Reference positions of the field snapshot values, (n,) m."""
        return self.sys.x

    def fields(self) -> dict:
        """Nodal fields for snapshots: u (n,) m, v (n,) m/s."""
        return {"fields/time": self.sys.t, "fields/u": self.sys.u.copy(), "fields/v": self.sys.v.copy()}


def build_model1d(scene, role: str, extent, n_cells, lumped_end_masses: bool,
                  force_weighting: str) -> Model1D:
    """Assemble a 1D participant over ``extent`` with ``n_cells`` equal springs, or over several parts
    (``extent`` a list of [x0, x1], ``n_cells`` a list): the CNEM of CNEM | DEM | CNEM. The parts are
    one node array with no spring between them (each part its own bar).

    Masses: rho A h per node (half at the two ends of each part when ``lumped_end_masses``,
    as the lumped linear bar; the chain gives every particle a full mass).
    Weights (coupled model only): continuum weight alpha for the CNEM, 1 - alpha
    for the DEM (:func:`common.numerics.weights.zones_weight`, every zone of the scene), at the node
    for masses and loads and at the spring midpoint for springs (``bond``: action = reaction, energy
    conserving), or at the node for the total spring force of that node (``particle``: paper eq. 69
    as written, applied alike in both models; it breaks action = reaction where the weight changes
    between neighbours).
    """
    parts = [tuple(extent)] if np.ndim(extent[0]) == 0 else [tuple(e) for e in extent]
    cells = [n_cells] if np.ndim(n_cells) == 0 else list(n_cells)
    mat, geo = scene.material, scene.geometry
    A = geo.area
    xs, ms, ks, hs = [], [], [], []
    for (p0, p1), nc in zip(parts, cells):
        xp = np.linspace(p0, p1, nc + 1)
        hp = (p1 - p0) / nc
        mp = np.full(nc + 1, mat.rho * A * hp)
        if lumped_end_masses:
            mp[[0, -1]] *= 0.5
        if ks:
            ks.append(np.zeros(1))  # no spring between two parts
        xs.append(xp), ms.append(mp), ks.append(np.full(nc, mat.E * A / hp)), hs.append(hp)
    x, mass, k = np.concatenate(xs), np.concatenate(ms), np.concatenate(ks)
    n = x.size
    h = hs[0]
    if scene.load.kind == "packet":  # the spacing the packet's dispersion is taken at: its starting part's
        xc0 = packet_parameters(scene)[1]
        h = next((hp for (p0, p1), hp in zip(parts, hs) if p0 <= xc0 <= p1), h)
    xm = 0.5 * (x[1:] + x[:-1])
    cut = k == 0.0  # the gaps between parts

    coupled = scene.model == "coupled"
    if coupled:
        zones = scene.zones
        cp = scene.coupling
        tol = _TOL * geo.length

        def weight(pos):
            return zones_weight(role, pos, zones, cp.weight, cp.eps, cp.alpha, snap=tol)

        w_node, w_spring = weight(x), weight(xm)
        node_overlap = np.zeros(n, bool)
        spring_overlap = np.zeros(n - 1, bool)
        bridge = np.zeros(n, bool)
        # dofs whose hat-function support (x_{i-1}, x_{i+1}) within their part meets an open zone (b0, b1)
        first = np.concatenate([[True], cut])
        last = np.concatenate([cut, [True]])
        left = np.where(first, x, np.concatenate([[x[0]], x[:-1]]))
        right = np.where(last, x, np.concatenate([x[1:], [x[-1]]]))
        for z in zones:
            node_overlap |= z.contains(x, tol)
            spring_overlap |= z.contains(xm, tol) & ~cut
            bridge |= (right > z.b0 + tol) & (left < z.b1 - tol)
        bridge = np.flatnonzero(bridge)
    else:
        w_node, w_spring = np.ones(n), np.ones(n - 1)
        node_overlap = np.zeros(n, bool)
        spring_overlap = np.zeros(n - 1, bool)
        bridge = np.zeros(0, dtype=int)

    particle_form = coupled and force_weighting == "particle"
    k_energy = k * w_spring
    k_spring = k if particle_form else k_energy
    node_force_weight = w_node.copy() if particle_form else None
    wmass = mass * w_node

    fixed = np.zeros(n, bool)
    L = geo.length
    for end in scene.bc.clamped:
        target = 0.0 if end == "left" else L
        if abs(x[0] - target) < _TOL * L:
            fixed[0] = True
        if abs(x[-1] - target) < _TOL * L:
            fixed[-1] = True
    if np.any(fixed[bridge]):
        raise SceneError("bc.clamped", list(scene.bc.clamped), "a clamped end cannot lie in the bridging zone")

    u = np.zeros(n)
    v = np.zeros(n)
    load = None
    free_end = n - 1 if abs(x[-1] - L) < _TOL * L else None
    ld = scene.load
    packet = None
    if ld.kind == "packet":
        kw, xc, width, amp = packet_parameters(scene)
        packet = (kw, xc, width, amp, ld.direction)
        u, v = packet_state(x, *packet, h, mat.bar_speed)
        if coupled:
            # the scene keeps the envelope below 5e-6 in the zone (PACKET_CLEARANCE); start the zone at rest
            u = np.where(node_overlap, 0.0, u)
            v = np.where(node_overlap, 0.0, v)
    elif ld.kind == "velocity":
        v = np.full(n, ld.magnitude)
    elif ld.kind == "step" and free_end is not None:
        f_end, rise = ld.magnitude * w_node[free_end], ld.rise_time

        def load(t, f_end=f_end, rise=rise, n=n, i=free_end):
            f = np.zeros(n)
            f[i] = f_end * (1.0 if rise <= 0 else min(t / rise, 1.0))
            return f
    u[fixed] = 0.0
    v[fixed] = 0.0

    sysm = Spring1D(x=x, mass=wmass, k_spring=k_spring, k_energy=k_energy, node_force_weight=node_force_weight,
                    fixed=fixed, u=u, v=v, load=load)

    cps = []
    specified = [(c.name, c.model, c.x) for c in scene.outputs.checkpoints] or default_checkpoints(scene)
    for name, model, xc in specified:
        if coupled and model != role:
            continue
        if not any(p0 - _TOL * L <= xc <= p1 + _TOL * L for p0, p1 in parts):
            continue
        cps.append((name, int(np.argmin(np.abs(x - xc))), float(xc)))
    return Model1D(role=role, scene=scene, sys=sysm, spacing=h, bridge_dofs=bridge,
                   node_overlap=node_overlap, spring_overlap=spring_overlap, checkpoints=cps, free_end=free_end,
                   packet=packet, node_weight=w_node)
