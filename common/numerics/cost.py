"""What a run will be before any process starts: its sizes, step count, wall time and memory.

``bdcouple run`` prints :func:`estimate` and refuses (exit 2) a run over
:data:`MAX_WALL_S` or :data:`MAX_STEPS` unless ``--yes``, and one whose memory exceeds the
machine's in any case; ``bdcouple check`` prints it too. A plain number is SI, so
``time.duration = 1`` is a second: 7e7 steps of the 1D chain, half a day, which this says
before it starts.

The model (docs/run-estimate.md has the measured table, the commands that regenerate it and the
estimate against real runs):

* particles: the packer's count for the DEM's domain (``dem_solver.packing``: n = round(phi V /
  (4/3 pi R^3 (1 + d^2))) with phi = :data:`PACKING_COMPACTNESS`, V the cylinder plus
  :data:`CLAMP_DEPTH_RADII` mean radii past a clamped end); 1D: the chain's spacing 2 R;
* CNEM nodes: ``cnem_solver.nodes``' layers of rings (ceil(L/h) + 1 layers of an axis node and
  round(R/h) rings of max(3, round(2 pi r / h)) nodes); a box: its grid; 1D: L/h + 1;
* mediator nodes: the same rings (round(L/h_B) + 1 layers) on the bridging zone shrunk to the DEM's hull
  (:data:`HULL_INSET_RADII` mean radii inside the section and the zone's DEM face), 1D: L_B/h_B + 1;
* the time step: safety times the smallest critical step, 2 R / c (chain) and h / c (1D
  continuum) exactly, :data:`DT_DEM_3D` R / c and :data:`DT_CNEM_3D` h / c_P in 3D (the solvers
  compute theirs by Lanczos; these factors are what they gave on the built-in scenes, within
  a factor 1.4 of every one checked), c = sqrt(E / rho), c_P the P-wave speed; the DEM's assumes
  the silica scenes' bond stiffness per material modulus (E_mu / E ~ 3.2);
* wall time: set-up plus steps times the step's cost, the sum of a fixed cost per process and
  step, the DEM's per particle, the CNEM's per node, the interface's per mediator node and bridge
  dof and, coupled, the messaging round trips (a coupled step's phases run one after the other:
  measured, the DEM's, the CNEM's and the interface's times add up to the step); the constants
  below were measured on the project's 2-core machine (docs/run-estimate.md), the wall time
  within -19 % / +21 % of the 13 runs checked there. A cold packing (the first run of a packing)
  adds :data:`PACKING_S_PER_PARTICLE` a particle, reported but not counted (later runs hit the cache).

``common`` does not import the solvers, so the packer's and node sets' formulas are repeated
here as numbers; tests/test_run_estimate.py compares them with the solvers' real counts. The
``scene`` arguments are a :class:`common.io.scene.Scene`, read by attribute (the numerics import
no I/O).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass


# ---- geometry of the models (dem_solver.packing, dem_solver.beam3d, interface_server.coupling3d)
PACKING_COMPACTNESS = 0.63   # dem_solver.packing.pack's target_compactness (its radii then jam at 0.60-0.62)
CLAMP_DEPTH_RADII = 3.0      # dem_solver.beam3d.CLAMP_DEPTH: the packing runs this far past a clamped end
HULL_INSET_RADII = 1.3       # the bridging zone shrinks to the particles' hull: measured 1.3-1.5 mean radii

# ---- critical time steps, as multiples of R / c (DEM) and h / c_P (CNEM), 3D
DT_DEM_3D = 0.65             # measured 0.63-0.68 (validation beams and paper beam, full and coupled)
DT_CNEM_3D = 0.65            # measured 0.65 (h = 4 mm) - 0.90 (h = 2 mm) full, 0.41-0.52 coupled (weighted)
DT_CNEM_3D_COUPLED = 0.45

# ---- per-step costs, s (2-core machine, docs/run-estimate.md)
STEP_FIXED_S = 30e-6               # per process and step: the Python loop, recording, progress
STEP_DEM_3D_PER_PARTICLE_S = 0.26e-6
STEP_CNEM_3D_PER_NODE_S = 0.21e-6
STEP_1D_PER_DOF_S = 6.5e-9
STEP_INTERFACE_PER_MEDIATOR_S = 0.9e-6     # the interface's solve and publish, per mediator node
STEP_INTERFACE_PER_BRIDGE_DOF_S = 0.35e-6  # ... and per bridge particle or node (the interpolations)
STEP_COUPLED_DEM_FACTOR = 1.2      # the coupled DEM's step per particle over the full DEM's (split step, weights)
STEP_COUPLED_CNEM_FACTOR = 1.3     # the coupled CNEM's, beside the interface on one CPU
STEP_MESSAGING_S = 0.3e-3          # a coupled step's round trips dem/cnem -> interface -> dem/cnem

# ---- set-up, s
SETUP_START_S = 1.5                # a 3D process's start: imports, compiled kernels from cache, transport
SETUP_START_1D_S = 0.9
SETUP_COUPLED_S = 1.3              # the handshake of three processes, the coupler's operators
SETUP_DEM_PER_PARTICLE_S = 0.05e-3  # a cached packing: bonds, masses, the critical step
SETUP_CNEM_S, SETUP_CNEM_PER_NODE_S = 0.5, 0.65e-3  # tetrahedralisation, shape functions, stiffness
SETUP_MEDIATOR_PER_NODE_S = 1.1e-3
PACKING_S_PER_PARTICLE = 1.0e-3    # a cold packing (dem_solver.packing's table: 13 s at 1e4, 88 s at 1e5)

# ---- memory, bytes (peak resident set of the processes)
MEM_PROCESS_B = 300 * 2**20        # a 3D process's interpreter, numba, scipy and zenoh
MEM_PROCESS_1D_B = 100 * 2**20
MEM_DEM_PER_PARTICLE_B = 16 * 2**10  # peak of a cold packing (12 KiB with a cached one)
MEM_CNEM_PER_NODE_B = 160 * 2**10  # the stiffness: 300-480 nonzeros per dof row
MEM_1D_PER_DOF_B = 1 * 2**10
MEM_MEDIATOR_PER_NODE2_B = 24      # the dense coupling matrix and its factor

# ---- what ``bdcouple run`` starts without --yes
MAX_WALL_S = 3600.0
MAX_STEPS = 10_000_000


def _rings(radius: float, h: float) -> int:
    """Nodes of one layer: the axis node and round(R/h) rings of max(3, round(2 pi r_j / h)) nodes."""
    n_r = max(1, int(round(radius / h)))
    return 1 + sum(max(3, int(round(2.0 * math.pi * radius * j / n_r / h))) for j in range(1, n_r + 1))


def _layers(length: float, h: float, rule: str = "round") -> int:
    """Layers (planes) at spacing about h: ceil(L/h) + 1 for a cylinder's CNEM nodes (at most h
    apart), round(L/h) + 1 for the mediator's rings and a box's grid (``cnem_solver.nodes``)."""
    q = length / h
    return max(1, int(math.ceil(q - 1e-9)) if rule == "ceil" else int(round(q))) + 1


def particle_count(scene) -> int:
    """DEM particles (0 without a DEM)."""
    total = 0
    for ext in scene.dem_extents:  # one part, or one per DEM region
        R = scene.dem.mean_radius
        length = ext[1] - ext[0]
        if scene.dim == 1:
            total += int(round(length / (2.0 * R))) + 1
            continue
        L = scene.geometry.length
        tol = 1e-9 * L
        clamps = (("left" in scene.bc.clamped and abs(ext[0]) < tol)
                  + ("right" in scene.bc.clamped and abs(ext[1] - L) < tol))
        g = scene.geometry
        extent = length + CLAMP_DEPTH_RADII * R * clamps
        if g.kind == "notched-box":  # the box over the part, less the slots' share in it
            n0, n1 = g.notch_x - 0.5 * g.notch_width, g.notch_x + 0.5 * g.notch_width
            inside = max(0.0, min(n1, ext[1]) - max(n0, ext[0]))
            slots = (2 if g.notch_sides == "both" else 1) * g.notch_depth * g.width * inside
            volume = g.width * g.height * extent - slots
        else:
            volume = math.pi * g.diameter**2 / 4.0 * extent
        d = scene.dem.dispersion
        total += int(round(PACKING_COMPACTNESS * volume / (4.0 / 3.0 * math.pi * R**3 * (1.0 + d * d))))
    return total


def cnem_node_count(scene) -> int:
    """CNEM nodes (0 without a CNEM)."""
    total = 0
    for x0, x1 in scene.cnem_extents:  # one part, or two (CNEM | DEM | CNEM)
        h, length = scene.cnem.h, x1 - x0
        if scene.dim == 1:
            total += int(round(length / h)) + 1
            continue
        g = scene.geometry
        if g.kind == "notched-box":
            total += _layers(length, h) * _layers(g.width, h) * _layers(g.height, h)
        else:
            total += _layers(length, h, "ceil") * _rings(g.diameter / 2.0, h)
    return total


def mediator_node_count(scene) -> int:
    """Mediator nodes of the bridging zone (0 unless coupled)."""
    if scene.model != "coupled":
        return 0
    h_B, L_B, n_z = scene.coupling.h_B, scene.coupling.L_B, len(scene.zones)
    if scene.dim == 1:
        return n_z * (int(round(L_B / h_B)) + 1)
    inset = HULL_INSET_RADII * scene.dem.mean_radius
    g = scene.geometry
    if g.kind == "notched-box":
        section = _layers(max(g.width - 2 * inset, h_B), h_B) * _layers(max(g.height - 2 * inset, h_B), h_B)
    else:
        section = _rings(max(g.diameter / 2.0 - inset, h_B), h_B)
    return n_z * _layers(max(L_B - inset, h_B), h_B) * section


def bridge_dof_count(scene, particles: int | None = None) -> int:
    """Particles and CNEM nodes the interface exchanges (coupled): particle centres in [b0, b1 + 2 R]
    and the CNEM's node layers in [b0, b1] plus the one below b0 (its support reaches the zone)."""
    if scene.model != "coupled":
        return 0
    R = scene.dem.mean_radius
    n_p = particle_count(scene) if particles is None else particles
    dem_len = (sum(x1 - x0 for x0, x1 in scene.dem_extents)
               + (CLAMP_DEPTH_RADII * R if scene.dim == 3 and "right" in scene.bc.clamped else 0.0))
    h = scene.cnem.h
    g = scene.geometry
    per_layer = (1 if scene.dim == 1 else _layers(g.width, h) * _layers(g.height, h) if g.kind == "notched-box"
                 else _rings(g.diameter / 2.0, h))
    n_pb, n_cb = 0.0, 0
    for z in scene.zones:
        n_pb += n_p * min(1.0, (z.b1 - z.b0 + 2.0 * R) / dem_len)
        p0, p1 = next(p for p in scene.cnem_extents if p[0] <= z.b0 + 1e-9 and z.b1 <= p[1] + 1e-9)
        n_x = _layers(p1 - p0, h, "ceil") - 1
        spacing = (p1 - p0) / n_x
        # the layers in the zone and the one beyond its continuum edge (its support reaches the zone)
        n_cb += (math.floor((z.b1 - p0) / spacing + 1e-9) - math.ceil((z.b0 - p0) / spacing - 1e-9) + 2) * per_layer
    return int(round(min(n_pb, n_p))) + n_cb


def critical_dt(scene) -> float:
    """The estimated smallest critical time step of the scene's models, s."""
    m = scene.material
    c = math.sqrt(m.E / m.rho)
    c_p = c * math.sqrt((1.0 - m.nu) / ((1.0 + m.nu) * (1.0 - 2.0 * m.nu)))
    steps = []
    if scene.model != "cnem":
        R = scene.dem.mean_radius
        steps.append(2.0 * R / c if scene.dim == 1 else DT_DEM_3D * R / c)
    if scene.model != "dem":
        h = scene.cnem.h
        if scene.dim == 1:
            steps.append(h / c)
        else:
            steps.append((DT_CNEM_3D_COUPLED if scene.model == "coupled" else DT_CNEM_3D) * h / c_p)
    return min(steps)


@dataclass(frozen=True)
class RunEstimate:
    """A run's estimated sizes and costs (SI: s, bytes)."""

    particles: int
    cnem_nodes: int
    mediator_nodes: int
    dt: float
    steps: int
    step_s: float
    setup_s: float
    cold_packing_s: float
    memory_b: float
    processes: int

    @property
    def wall_s(self) -> float:
        """Set-up plus stepping (a cold packing not counted)."""
        return self.setup_s + self.steps * self.step_s

    @property
    def too_long(self) -> bool:
        return self.wall_s > MAX_WALL_S or self.steps > MAX_STEPS

    def lines(self) -> list[str]:
        """The estimate as a few readable lines."""
        parts = [f"{self.particles:,} particles" if self.particles else "",
                 f"{self.cnem_nodes:,} CNEM nodes" if self.cnem_nodes else "",
                 f"{self.mediator_nodes:,} mediator nodes" if self.mediator_nodes else ""]
        out = [f"run estimate: {', '.join(p for p in parts if p)}; {self.processes} process"
               + ("es" if self.processes > 1 else ""),
               f"  {self.steps:,} steps of dt ~ {self.dt:.3g} s, ~{format_duration(self.wall_s)} "
               f"({format_duration(self.setup_s)} set-up + {1e3 * self.step_s:.3g} ms a step), "
               f"memory ~{format_bytes(self.memory_b)}"]
        if self.cold_packing_s >= 10.0:
            out.append(f"  a packing not yet cached adds ~{format_duration(self.cold_packing_s)} (once)")
        return out


def format_duration(s: float) -> str:
    if s < 120:
        return f"{s:.3g} s"
    if s < 3600:
        return f"{s / 60:.3g} min"
    if s < 3 * 86400:
        return f"{s / 3600:.3g} h"
    return f"{s / 86400:.3g} days"


def format_bytes(b: float) -> str:
    for unit, f in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if b >= f:
            return f"{b / f:.3g} {unit}"
    return f"{b / 2**10:.3g} KiB"


def estimate(scene) -> RunEstimate:
    """The estimate of module doc for ``scene`` (no process started, nothing imported from the solvers)."""
    n_p, n_c, n_b = particle_count(scene), cnem_node_count(scene), mediator_node_count(scene)
    n_bridge = bridge_dof_count(scene, n_p)
    coupled = scene.model == "coupled"
    dt = scene.time.dt if scene.time.dt is not None else scene.time.safety * critical_dt(scene)
    steps = max(1, math.ceil(scene.time.duration / dt - 1e-9))
    procs = len(scene.roles)
    if scene.dim == 1:
        step = procs * STEP_FIXED_S + STEP_1D_PER_DOF_S * (n_p + n_c + n_b)
        setup = SETUP_START_1D_S
        memory = procs * MEM_PROCESS_1D_B + MEM_1D_PER_DOF_B * (n_p + n_c + n_b)
        cold = 0.0
    else:
        step = (procs * STEP_FIXED_S
                + STEP_DEM_3D_PER_PARTICLE_S * n_p * (STEP_COUPLED_DEM_FACTOR if coupled else 1.0)
                + STEP_CNEM_3D_PER_NODE_S * n_c * (STEP_COUPLED_CNEM_FACTOR if coupled else 1.0)
                + STEP_INTERFACE_PER_MEDIATOR_S * n_b + STEP_INTERFACE_PER_BRIDGE_DOF_S * n_bridge)
        build = max(SETUP_DEM_PER_PARTICLE_S * n_p, (SETUP_CNEM_S + SETUP_CNEM_PER_NODE_S * n_c) if n_c else 0.0)
        setup = SETUP_START_S + build + SETUP_MEDIATOR_PER_NODE_S * n_b
        memory = (procs * MEM_PROCESS_B + MEM_DEM_PER_PARTICLE_B * n_p + MEM_CNEM_PER_NODE_B * n_c
                  + MEM_MEDIATOR_PER_NODE2_B * n_b**2)
        cold = PACKING_S_PER_PARTICLE * n_p
    if coupled:
        step += STEP_MESSAGING_S
        setup += SETUP_COUPLED_S
    return RunEstimate(particles=n_p, cnem_nodes=n_c, mediator_nodes=n_b, dt=dt, steps=steps, step_s=step,
                       setup_s=setup, cold_packing_s=cold, memory_b=memory, processes=procs)


def machine_memory() -> float | None:
    """This machine's physical memory, bytes (None where the system does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None
