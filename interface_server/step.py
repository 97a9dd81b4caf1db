"""The interface's part of the coupled step (docs/physics.md section 3.4, steps 4-5), for the
interface process and the in-process driver alike.

:class:`InterfaceStep` builds the coupler from the two sides' bridge descriptions (refusing a
singular A before any step), and each step turns the predicted bridge velocities v* into the
corrections g of both sides: solve A lambda = C_C v*_C - c_D v*_D, then split
g_C = -M^-1 C_C^T lambda, g_D = +m^-1 c_D^T lambda. The 1D/3D difference of the couplers'
arguments is handled here only. No messaging and no files: the callers add those.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from common.errors import SolverError
from interface_server.coupling import SideData
from interface_server.coupling3d import Circle, Rectangle, make_coupler
from interface_server.zones import ZonedCoupler

log = logging.getLogger(__name__)

COND_LIMIT = 1e12  # beyond this the per-step solve loses more than 4 of the 16 digits of the multipliers


def section_of(scene):
    """The beam's cross-section: a circle of radius D/2, or the box's width x height rectangle."""
    g = scene.geometry
    if g.kind == "notched-box":
        return Rectangle((-0.5 * g.width, -0.5 * g.height), (0.5 * g.width, 0.5 * g.height))
    return Circle(0.5 * g.diameter)


def build_coupler(scene, cnem: SideData, dem: SideData, dt: float):
    """The scene's coupler: 1D, or 3D with the beam's circular section of radius D/2; with several
    bridging zones one per zone (:class:`interface_server.zones.ZonedCoupler`)."""
    cp = scene.coupling
    options = {"section": section_of(scene)} if scene.dim == 3 else {}

    def make(c: SideData, d: SideData, zone: tuple[float, float]):
        return make_coupler(c, d, zone, cp.h_B, cp.junction_length, dt, **options)

    zones = scene.zones
    if len(zones) == 1:
        return make(cnem, dem, zones[0].extent)
    return ZonedCoupler(cnem, dem, zones, make, dt)


def check_conditioning(cond: float, scene) -> None:
    """Refuse a singular or hopelessly ill-conditioned A (eq. 76) with the likely cause, before any step."""
    if math.isfinite(cond) and 1.0 <= cond <= COND_LIMIT:
        if cond > 1e8:
            log.warning("Cond(A) = %.3g is high: the multipliers carry ~%d fewer digits", cond, int(math.log10(cond)))
        return
    cp = scene.coupling
    hint = ""
    if scene.dim == 3 and cp.h_B < 2 * scene.dem.mean_radius:
        hint = (f"; the mediator (h_B = {cp.h_B:.3g} m) is finer than the particles "
                f"(2 R = {2 * scene.dem.mean_radius:.3g} m): it asks for more constraints than they can meet")
    raise SolverError(f"the coupling matrix A is singular to working precision (Cond(A) = {cond:.3g}, "
                      f"limit {COND_LIMIT:.0e}){hint}; use a coarser mediator (coupling.h_B), a junction "
                      f"length l > 0 or a larger coupling.eps")


@dataclass
class Correction:
    """One step's answer: g per role, (nb, dim) m/s^2; the multipliers (n_B,) or (n_B, 3); the
    largest constraint residual (m/s) before and after the correction (after: None unless asked)."""

    g: dict
    lam: np.ndarray
    residual_before: float
    residual: float | None


#: how far a bridge dof's weight may lie from the scene's law (round-off of the law's cubic, 1e-15, with
#: room for an adapter computing it its own way)
WEIGHT_TOL = 1e-9


def check_weights(role: str, side: SideData, scene) -> None:
    """The weights a solver sent with its bridge (protocol version 2) are the scene's weight law at
    the dofs' positions (:func:`common.numerics.weights.zones_weight`, every zone; a dof within 1e-9 L of a zone
    end may take either side's value, the 1D models' rule); ProtocolError naming the sender, the
    worst dof and both values otherwise: a model weighted by another law would couple silently wrong."""
    from common.errors import ProtocolError
    from common.numerics.weights import zones_weight

    if side.weights is None:
        return
    cp, x, zones = scene.coupling, side.positions[:, 0], scene.zones
    law = [zones_weight(role, x, zones, cp.weight, cp.eps, cp.alpha, snap=snap)
           for snap in (0.0, 1e-9 * scene.geometry.length)]
    off = np.minimum(np.abs(side.weights - law[0]), np.abs(side.weights - law[1]))
    if off.max() > WEIGHT_TOL:
        k = int(np.argmax(off))
        where = ", ".join(f"[{z.b0:g}, {z.b1:g}] m" for z in zones)
        raise ProtocolError(f"{role}: bridge weights are not the scene's weight law ({cp.weight}, eps = {cp.eps:g}, "
                            f"zone {where}): {int(np.sum(off > WEIGHT_TOL))} "
                            f"dofs off, the worst at x = {x[k]:.6g} m: {side.weights[k]:.6g}, the law "
                            f"{law[0][k]:.6g}")


class InterfaceStep:
    """The coupler of one run and its per-step solve; ``sides`` maps "cnem" and "dem" to SideData."""

    def __init__(self, scene, sides: dict[str, SideData], dt: float):
        for role, side in sides.items():
            check_weights(role, side, scene)
        t0 = time.perf_counter()
        self.coupler = build_coupler(scene, sides["cnem"], sides["dem"], dt)
        self.setup_s = time.perf_counter() - t0
        check_conditioning(self.coupler.cond_A, scene)
        self.shapes = {r: (s.ids.size, s.positions.shape[1]) for r, s in sides.items()}
        self.dim = sides["cnem"].positions.shape[1]
        self.lam = None  # the last step's multipliers (a checkpoint keeps them)

    def __call__(self, v: dict[str, np.ndarray], residual: bool = True) -> Correction:
        """The corrections from the predicted bridge velocities v[role] (nb, dim) m/s; ``residual``:
        also the residual after the correction (it costs about one more solve)."""
        c = self.coupler
        if self.dim == 1:   # the 1D coupler works on flat vectors
            res = c.solve(v["cnem"][:, 0], v["dem"][:, 0], residual=residual)
        else:
            res = c.solve(v["cnem"], v["dem"], residual=residual)
        g = {r: res[f"g_{r}"].reshape(self.shapes[r]) for r in ("dem", "cnem")}
        self.lam = res["lambda"]
        return Correction(g, res["lambda"], res["residual_before"], res["residual"])

    def save_state(self) -> dict:
        """The interface's state between steps (checkpoint / restart): the last multipliers. The solve
        itself keeps nothing from step to step (a direct factorisation of A, built from the bridges'
        reference positions at set-up), so a restarted interface needs only its step counter."""
        return {"lambda": None if self.lam is None else np.array(self.lam)}

    def load_state(self, state: dict) -> None:
        lam = state.get("lambda")
        self.lam = None if lam is None else np.array(lam)
