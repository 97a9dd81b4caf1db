"""The scene's sections as frozen dataclasses (SI units), with their defaults and the names of the
choices each field allows. Parsing, conversion and checks are :mod:`common.io.scene`, which
offers every name here too."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

MODELS = ("coupled", "dem", "cnem")
WEIGHTS = ("constant", "linear", "cubic")
FORCE_WEIGHTINGS = ("bond", "particle")
LOAD_KINDS = ("packet", "step", "transverse", "torque", "velocity", "pulse", "none")
FAILURES = ("none", "beam_stress", "hydrostatic")
CONTACTS = ("none", "hertz", "hertz-mindlin")
DEM_ENGINES = ("builtin", "lammps")
GEOMETRIES = ("bar1d", "cylinder", "notched-box")
PACKET_CLEARANCE = 3.5  # packet centre to bridging zone, in envelope widths: exp(-3.5^2) = 4.8e-6


# --------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class Geometry:
    """Body shape. ``bar1d``: a bar along x in [0, length] of circular cross-section;
    ``cylinder``: the 3D one. ``notched-box`` (3D, model = cnem): the box [0, length] x
    [-width/2, width/2] x [-height/2, height/2] with a through-slot (along y) of width
    ``notch_width`` centred at x = ``notch_x``, ``notch_depth`` deep from the top face
    (``notch_sides = "top"``) or from both z faces (``"both"``); ``diameter`` is unused."""

    kind: str = "bar1d"
    length: float = 0.02  # m
    diameter: float = 0.002  # m
    width: float = 0.01  # m (notched-box)
    height: float = 0.01  # m (notched-box)
    notch_x: float = 0.05  # m (notched-box)
    notch_width: float = 0.002  # m (notched-box)
    notch_depth: float = 0.003  # m (notched-box)
    notch_sides: str = "top"  # notched-box

    @property
    def area(self) -> float:
        """Cross-section area (un-notched), m^2."""
        if self.kind == "notched-box":
            return self.width * self.height
        return math.pi * self.diameter**2 / 4.0


@dataclass(frozen=True)
class Material:
    """Isotropic linear elastic material (SI)."""

    E: float = 72.5e9  # Pa
    nu: float = 0.17
    rho: float = 2200.0  # kg/m^3
    tensile_strength: float | None = None  # Pa; None: not given (an elastic scene)

    @property
    def bar_speed(self) -> float:
        """sqrt(E/rho), m/s."""
        return math.sqrt(self.E / self.rho)


@dataclass(frozen=True)
class DEM:
    """Discrete model. In 1D the chain spacing is ``2 * mean_radius``.

    3D: spheres of radii mean_radius (1 +- dispersion) packed by the cooker with
    ``seed``, bonded where the gap is below ``bond_gap`` times the mean radius, by
    Euler-Bernoulli beams of modulus ``E_mu``, Poisson ratio ``nu_mu`` and radius
    ``r_mu`` times the mean radius of the pair (paper Table 3 for silica).

    ``E_mu`` and ``r_mu`` default to None (``"auto"`` in the file): the DEM derives them from
    ``material.E`` and ``material.nu`` by its packing family's calibration curve, so the
    discrete model follows the material; explicit numbers override the calibration.

    ``mass`` (3D beams): ``inertia`` (default), the lateral wall layer's particles denser than the
    bulk's so that the beam carries the continuum's mass and its polar moment of inertia
    (:func:`dem_solver.beam3d.inertia_matched_density`); or ``uniform``, one particle density
    carrying the mass only (the polar inertia ~2-4 % short: torsional f0 1-2 % high).

    Fracture (3D): ``failure`` ``none`` (elastic bonds), ``beam_stress`` (a bond breaks for good
    when its section's stress exceeds ``strength``, :mod:`dem_solver.failure`; ``failure_stress``
    ``normal`` = N/A + |M| r_b/I or ``von_mises`` with torsion and shear) or ``hydrostatic`` (a
    particle whose hydrostatic virial stress exceeds ``strength`` loses its bonds); ``strength`` the micro
    strength (Pa), None (``"auto"``) = from ``material.tensile_strength`` by the strength
    calibration. ``contacts``: unbonded particles repel on overlap (``hertz``; ``hertz-mindlin``
    adds friction of coefficient ``friction``).

    ``engine`` (3D): the code that steps the ``dem`` process, ``builtin`` (this project's) or
    ``lammps`` (LAMMPS's BPM package on the same packing, bonds, loads and weights; the optional
    extra ``pip install -e '.[lammps]'``, docs/adapters.md); ``ranks`` the MPI ranks it runs on
    (``lammps`` only; the process's rank 0 alone speaks to the others).

    ``packing`` (coupled, 3D): ``region`` (each DEM region packed alone) or ``body`` (the particles
    of the full DEM's packing of the whole body, seed ``seed``, cut to the DEM regions: the coupled
    run and the full DEM of the same seed hold the same particles where both have them, so that
    what differs between them is the coupling, not the packing's randomness).
    """

    mean_radius: float = 5e-5  # m
    dispersion: float = 0.25
    seed: int = 0
    bond_gap: float = 0.01
    E_mu: float | None = None  # Pa; None = auto (from material.E, material.nu)
    nu_mu: float = 0.3
    r_mu: float | None = None  # None = auto (from material.E, material.nu)
    mass: str = "inertia"
    failure: str = "none"
    failure_stress: str = "normal"
    strength: float | None = None  # Pa; None = "auto": from material.tensile_strength
    contacts: str = "none"
    friction: float = 0.0
    engine: str = "builtin"
    ranks: int = 1
    packing: str = "region"


@dataclass(frozen=True)
class CNEM:
    """Continuum model; ``h`` is the nodal spacing h_C.

    3D: ``stabilisation`` a of the nodal integration, K = (1 - a) K_SCNI + a K_subcell
    (0 = plain SCNI, which has spurious low-energy modes); ``mass`` ``inertia`` re-weights
    the lumped masses across the section to the exact polar inertia, ``lumped`` is rho V_L.
    """

    h: float = 4e-4  # m
    stabilisation: float = 0.5
    mass: str = "inertia"


@dataclass(frozen=True)
class Regions:
    """Model extents along x. The DEM occupies [dem_start - dem_lead, length], the CNEM
    [0, dem_start + L_B]; the bridging zone is [dem_start, dem_start + L_B].

    ``dem_end`` (None, ``"auto"`` in a file: the body's end x = length): a DEM region that stops
    inside the body, [dem_start, dem_end], has a second bridging zone [dem_end - L_B, dem_end] and
    a second CNEM part [dem_end - L_B, length] (CNEM | DEM | CNEM); ``dem_start = 0`` with such an
    end puts the DEM at the body's start (DEM | CNEM, one zone). The DEM is packed ``dem_lead``
    beyond each zone. ``dem_regions`` ([[start, end], ...], in order, apart): several DEM regions
    in place of [dem_start, dem_end], each with its zones, the CNEM in the parts between them
    (CNEM | DEM | CNEM | DEM | CNEM); one DEM process holds them all, each its own packing.

    ``dem_lead`` (coupled): the DEM packing starts that far before the zone, so that particle
    centres reach the zone's face x = dem_start (a packing's centres stop ~R inside its own end
    face, and the coupler shrinks the zone to the particles' hull); the particles in the lead
    carry the weight eps and are not constrained. ``"auto"``: three mean radii
    (:data:`common.numerics.coupling_rules.DEM_LEAD_RADII`), resolved when the scene is read.

    ``dem`` (coupled): ``given`` (``dem_start`` as written) or ``auto``: before the run a full-CNEM
    pre-run of the scene records per node the peak of the failure criterion's continuum equivalent
    (largest principal stress; ``hydrostatic``: the mean stress), and the DEM goes wherever it exceeds
    ``auto_threshold`` times ``material.tensile_strength``, widened by max(5 particle diameters, the P
    wave's travel in the shortest load time), with the bridging zone outside
    (:mod:`common.numerics.auto_region`); nothing over it: the run is a full CNEM, no room for a zone:
    a full DEM. ``auto_threshold`` 0.5: the DEM's first bond fails at 69 % of its calibrated strength
    (docs/validation.md 9.1), half leaves a further 1.4 for the bonds' scatter about the continuum's
    stress. ``auto_record``: written by the resolver, the pre-run's record (left empty in a file)."""

    dem_start: float = 0.01  # m
    dem_lead: float = 0.0  # m
    dem_end: float | None = None  # m; None: the body's end
    dem_regions: tuple[tuple[float, float], ...] = ()  # m; several DEM regions (over dem_start, dem_end)
    dem: str = "given"
    auto_threshold: float = 0.5
    auto_record: str = ""


@dataclass(frozen=True)
class Coupling:
    """Bridging-domain parameters (paper section 4.2 names).

    ``weight``: continuum weight alpha over the bridging zone (constant, linear
    or C1 cubic), clipped to [eps, 1 - eps]; ``alpha``: its value for
    ``constant``; ``l``: junction length (0 = L2 coupling, None in the file as
    ``"auto"`` = h_B); ``h_B``: mediator spacing; ``L_B``: bridging width
    (``"auto"`` for either: the rules of paper section 4.3 in
    :mod:`common.numerics.coupling_rules`, resolved when the scene is built; ``auto``
    names the ones the rules chose);
    ``force_weighting``: ``bond`` (each bond at its midpoint, energy
    conserving) or ``particle`` (each particle's force by its own weight, as
    paper eq. 69 is written);
    ``on_crack_in_zone``: what a bond broken in the zone (DEM weight < 1) does to the run: ``stop``
    (a SolverError naming where and how far to move the zone) or ``warn`` (run on; the summary's
    ``crack_in_zone_*`` keys say so). The zone makes the particles follow the continuum's field,
    which holds a crack there shut: its fracture is not the DEM's.
    """

    weight: str = "cubic"
    alpha: float = 0.5
    eps: float = 0.05
    l: float | None = None  # m; None = auto (= h_B)
    h_B: float = 2e-4  # m
    L_B: float = 2e-3  # m
    force_weighting: str = "bond"
    on_crack_in_zone: str = "stop"
    auto: tuple[str, ...] = ()  # which of h_B, L_B, l were "auto"

    @property
    def junction_length(self) -> float:
        """The junction length l actually used (``auto`` resolved to h_B), m."""
        return self.h_B if self.l is None else self.l


@dataclass(frozen=True)
class Load:
    """Loading.

    ``packet``: a Gaussian-modulated wave packet u = magnitude exp(-((x-x0)/width)^2)
    cos(k (x-x0)) moving in ``direction`` (-1 toward -x), with k from
    ``wavelength`` or ``kh`` (k times h_C; ``kh = 0`` is a plain Gaussian pulse); ``step``: an axial force
    ``magnitude`` (N) at the free end x = length, ramped over ``rise_time``
    then held; ``velocity``: uniform initial velocity ``magnitude`` (m/s); ``pulse`` (3D): a
    compressive traction of peak ``magnitude`` (Pa) on the face x = length, rising over
    ``rise_time`` and decaying linearly to zero at ``pulse_duration`` (a triangular pulse).
    ``face`` (pulse): the struck face, ``end`` (x = length, the default) or ``start`` (x = 0, so that in
    a coupled scene the continuum takes the blow and the DEM at x = length holds the free face);
    ``"auto"``: ``start`` for a coupled pulse (the DEM, at x = length, must hold the spall plane), ``end``
    otherwise (the full models' bar as it always was), resolved when the scene is read.
    """

    kind: str = "step"
    magnitude: float = 1000.0  # m (packet), N (step), m/s (velocity)
    rise_time: float = 0.0  # s
    center: float | None = None  # m (packet); None = middle of the source model's pure part
    width: float | None = None  # m (packet); None = one wavelength
    wavelength: float | None = None  # m (packet)
    kh: float | None = None  # k * h_C (packet)
    direction: int = -1
    pulse_duration: float = 0.0  # s (pulse)
    face: str = "end"  # the struck face (pulse): end (x = length) or start (x = 0)


@dataclass(frozen=True)
class BC:
    """Boundary conditions: which bar ends are clamped ("left" = x = 0, "right" = x = length)."""

    clamped: tuple[str, ...] = ("left",)


@dataclass(frozen=True)
class Time:
    """Time integration. ``dt`` None = the critical step times ``safety``."""

    duration: float = 1e-5  # s
    safety: float = 0.8
    dt: float | None = None  # s
    allow_unstable: bool = False


@dataclass(frozen=True)
class CheckPoint:
    """A probe: the model's dof nearest to x (1D)."""

    name: str
    model: str
    x: float  # m


@dataclass(frozen=True)
class Outputs:
    """What is written. ``interval``: steps between time-series samples;
    ``field_interval``: steps between field snapshots; ``checkpoints``: empty =
    the paper's four (CnemCheckPoint, OverlapCnemCheckPoint,
    OverlapDemCheckPoint, DemCheckPoint) placed automatically.
    ``checkpoint_interval``: how often every process saves its whole state for a restart
    (``bdcouple run --resume RUN``; docs/results-format.md): an integer is steps, a time with its
    unit (``"50 us"``) is rounded to whole steps; 0 is off."""

    interval: int = 1
    field_interval: int = 10
    checkpoints: tuple[CheckPoint, ...] = ()
    dir: str = "runs"
    checkpoint_interval: int | float = 0  # steps (int) or s (float); 0: no checkpoints


@dataclass(frozen=True)
class Transport:
    """Messaging timeouts (s).

    ``handshake_timeout`` bounds the wait for a peer that has not shown up (no liveliness token);
    a peer whose token is present is setting up (a cold packing, the critical time step, the
    coupler) and is waited for up to ``setup_timeout``; ``timeout`` bounds every later message.
    ``affinity``: the processes' CPU placement on a host (:mod:`common.transport.affinity`).
    ``mode``: how processes started by hand reach each other (``--mode`` overrides it): ``peer``,
    direct links (the interface listens, the solvers connect to it), or ``client``, every process
    connects to a Zenoh router (``bdcouple router``) that routes between them
    (:mod:`common.transport.links`). ``bdcouple run`` always uses peers on loopback.
    ``tls``: a folder made by ``bdcouple certs`` (empty: no TLS): every link TLS (``tls/`` endpoints),
    each process with its own certificate; ``tls_mutual``: listeners accept only peers with a
    certificate of the folder's CA; ``password_file``: the process's password to its router (client
    mode, the user being the role; a file readable by its owner alone; default the ``tls`` folder's
    ``<role>.password``). ``--tls``, ``--tls-mutual``
    and ``--password-file`` override them."""

    timeout: float = 30.0
    handshake_timeout: float = 120.0
    setup_timeout: float = 21600.0
    affinity: str = "auto"
    mode: str = "peer"
    tls: str = ""
    tls_mutual: bool = False
    password_file: str = ""


@dataclass(frozen=True)
class Check:
    """What the scene parser checks beyond types and ranges. ``plausibility``: physical quantities
    inside the ranges of :mod:`common.io.plausibility` (a plain number is SI: ``E = 70`` is 70 Pa)."""

    plausibility: bool = True


@dataclass(frozen=True)
class Scene:
    """A whole run. ``text`` is the resolved TOML (overrides applied) that produced it."""

    name: str
    description: str
    model: str
    dim: int
    geometry: Geometry
    material: Material
    dem: DEM
    cnem: CNEM
    regions: Regions
    coupling: Coupling
    load: Load
    bc: BC
    time: Time
    outputs: Outputs
    transport: Transport
    check: Check = field(default_factory=Check)
    text: str = field(default="", repr=False, compare=False)

    # ---- derived extents (m)
    @property
    def dem_region(self) -> tuple[float, float]:
        """[start, end] of the DEM region along x (coupled model), zones included, m; ValueError with several
        (:attr:`dem_regions`)."""
        regs = self.dem_regions
        if len(regs) > 1:
            raise ValueError(f"the scene has {len(regs)} DEM regions; this part of bdcouple knows one")
        return regs[0]

    @property
    def dem_regions(self) -> tuple[tuple[float, float], ...]:
        """Every DEM region [start, end] along x (coupled model), zones included, in order, m."""
        if self.regions.dem_regions:
            return tuple(self.regions.dem_regions)
        end = self.regions.dem_end
        return ((self.regions.dem_start, self.geometry.length if end is None else end),)

    @property
    def zones(self) -> tuple:
        """The bridging zones (:class:`common.numerics.weights.Zone`), increasing along x: one at each DEM
        region's start inside the body (DEM beyond it), one at each end inside the body (DEM before it).
        For a reference run (``dem``, ``cnem``): where the coupled scene's are (its check points and packet
        are placed by them)."""
        from common.numerics.weights import zones_of

        return zones_of(self.dem_regions, self.coupling.L_B, self.geometry.length)

    @property
    def bridge(self) -> tuple[float, float]:
        """Bridging zone [b0, b1] along x (coupled model) of a scene with one zone and the DEM beyond it
        (the layout every part knew before several zones); ValueError otherwise: use :attr:`zones`."""
        zs = self.zones
        if not zs or (len(zs) == 1 and zs[0].dem_side > 0):
            b0 = self.regions.dem_start
            return (b0, b0 + self.coupling.L_B)
        raise ValueError(f"this part of bdcouple knows one bridging zone with the DEM beyond it; the scene has "
                         f"{len(zs)} zone(s) ({', '.join(f'[{z.b0:g}, {z.b1:g}] m' for z in zs)}): not yet supported "
                         "here")

    @property
    def dem_extents(self) -> tuple[tuple[float, float], ...]:
        """The DEM's parts [x0, x1] (packed ``dem_lead`` beyond each zone), () without a DEM, m."""
        if self.model == "cnem":
            return ()
        L = self.geometry.length
        if self.model == "dem":
            return ((0.0, L),)
        lead = self.regions.dem_lead
        return tuple((a - lead if a > 0 else 0.0, b + lead if b < L else L) for a, b in self.dem_regions)

    @property
    def dem_extent(self) -> tuple[float, float] | None:
        """[x0, x1] of a DEM in one part, or None when the model has no DEM; ValueError for several parts
        (:attr:`dem_extents`)."""
        parts = self.dem_extents
        if not parts:
            return None
        if len(parts) > 1:
            raise ValueError(f"the DEM has {len(parts)} parts here ({parts}); this part of bdcouple knows one")
        return parts[0]

    @property
    def cnem_extents(self) -> tuple[tuple[float, float], ...]:
        """The CNEM's parts [x0, x1] along x: (), one, or several (between and beside the DEM regions), m."""
        if self.model == "dem":
            return ()
        L = self.geometry.length
        if self.model == "cnem":
            return ((0.0, L),)
        L_B, out, prev = self.coupling.L_B, [], None   # prev: the end of the DEM region before, None: none
        for a, b in self.dem_regions:
            if a > 0:
                out.append((0.0 if prev is None else prev - L_B, a + L_B))
            prev = b
        if prev < L:
            out.append((prev - L_B, L))
        return tuple(out)

    @property
    def cnem_extent(self) -> tuple[float, float] | None:
        """[x0, x1] of a CNEM in one part, or None when the model has no CNEM; ValueError for two parts
        (use :attr:`cnem_extents`)."""
        parts = self.cnem_extents
        if not parts:
            return None
        if len(parts) > 1:
            raise ValueError(f"the CNEM has {len(parts)} parts here ({parts}); this part of bdcouple knows one")
        return parts[0]

    @property
    def roles(self) -> tuple[str, ...]:
        """The processes this scene runs."""
        return {"coupled": ("dem", "cnem", "interface"), "dem": ("dem",), "cnem": ("cnem",)}[self.model]
