"""The run report's 3D metrics: the free-end response next to beam theory (or the notched box's
estimate), and a pulse-loaded bar's spall next to the 1D theory."""
from __future__ import annotations

import math
from typing import Any

from common.io.report_data import array as _array
from common.io.report_data import role_data as _role_data


def _beam_metrics(run: dict, solver_roles: list[str]) -> dict:
    """u_mean / f0 of the free-end response next to beam theory (3D beam scenes).

    The response is the free end's mean displacement along the load (x for
    ``step``, y for ``transverse``) or its mean rotation about x (``torque``);
    f0 is its dominant frequency (:func:`common.numerics.beam_theory.dominant_frequency`)
    and u_mean its time mean over the whole periods of f0 that the run holds.
    """
    from common.io.scene import loads_scene
    from common.io.compare import free_end
    from common.numerics.beam_theory import beam_theory, notched_box_theory, response_metrics

    text = run.get("scene") or next((run[r]["attrs"].get("scene") for r in solver_roles if run[r]["attrs"].get("scene")),
                                    None)
    if not text:
        return {}
    try:
        scene = loads_scene(text)
    except Exception:  # a scene this build cannot read: no beam metrics
        return {}
    if scene.dim != 3:
        return {}
    if scene.load.kind == "pulse":
        return _spall_metrics(run, scene, solver_roles)
    g, m, ld = scene.geometry, scene.material, scene.load
    if g.kind == "notched-box":  # no closed-form theory: the 1D estimate, labelled as one
        est = notched_box_theory(scene)
        out = {"theory_u_mean": None, "theory_f0": None, "response": est["response"], "u_mean": None, "f0": None,
               "estimate_u_mean": est["u_mean"], "estimate_f0": est["f0"],
               "estimate_note": "notched box: 1D elongation F/E((L - w)/A + w/A_lig) (short of the 3D value by "
                                "the notch's stress concentration) and the un-notched quarter-wave c/(4L)"}
        tension = False
    else:
        th = beam_theory(ld.kind, ld.magnitude, g.length, g.diameter, m.E, m.nu, m.rho)
        out = {"theory_u_mean": th["u_mean"], "theory_f0": th["f0"], "response": th["response"],
               "u_mean": None, "f0": None}
        if "f0_timoshenko" in th:  # bending: Timoshenko's beam next to Euler-Bernoulli's
            out.update({"theory_u_mean_timoshenko": th["u_mean_timoshenko"], "theory_f0_timoshenko": th["f0_timoshenko"]})
        tension = ld.kind == "step"  # a bar in tension: the next longitudinal modes f1 = 3 f0, f2 = 5 f0 too
    if tension:
        out.update({"theory_f1": th["f1"], "theory_f2": th["f2"], "f1": None, "f2": None})
    fe = free_end(run, scene)  # the DEM's free end, or the CNEM's where the DEM holds none (CNEM | DEM | CNEM)
    if fe is None:
        return out
    t, y, _ = fe
    m_ = response_metrics(t, y, higher_modes=(3, 5) if tension else ())
    out.update({k: v for k, v in m_.items() if v is not None})
    return out


def _spall_metrics(run: dict, scene, solver_roles: list[str]) -> dict:
    """A pulse-loaded bar: the broken bonds, the first failure and the spall plane (common.io.fracture)
    next to the 1D theory (common.numerics.spall); a model that cannot fracture says so."""
    from common.io.fracture import spall_plane
    from common.numerics.spall import first_tension, free_face, pullback, section_stress, spall_theory

    g, m, ld = scene.geometry, scene.material, scene.load
    out: dict[str, Any] = {"theory_spall_distance": None, "theory_spall_time": None, "spall_distance": None,
                           "spall_time": None, "broken_bonds": None, "first_failure_time": None,
                           "fracture_note": None}
    if m.tensile_strength is not None:
        th = spall_theory(g.length, m.E, m.rho, ld.magnitude, m.tensile_strength, ld.pulse_duration, ld.rise_time)
        out.update(theory_spall_distance=th["distance"], theory_spall_time=th["time"])
    d = _role_data(run, "dem")
    if d is None or scene.dem.failure == "none":
        out["fracture_note"] = ("a linear-elastic continuum cannot fracture: no spall is computed"
                                if d is None else "dem.failure = none: the bonds cannot break")
        return out
    mid, tf = _array(d, "fracture/bond_midpoint"), _array(d, "fracture/bond_t_fail")
    if mid is None or tf is None:
        return out
    x_free, outward = free_face(g.length, ld.face)  # the face the pulse does not strike (load.face)
    out.update(spall_plane(mid, tf, x_free=x_free, bin_width=2.0 * scene.dem.mean_radius))
    # the free face's record (its velocity out of the bar, along the outward normal): peak, pull-back, strength
    v = _array(d, "rear_face/velocity")
    c = math.sqrt(m.E / m.rho)
    pb = pullback(_array(d, "time"), None if v is None else outward * v, m.rho, c, out["spall_distance"],
                  smooth=g.diameter / c)
    out.update(free_face_peak=pb["peak"], free_face_minimum=pb["minimum"], pullback_strength=pb["strength"],
               theory_free_face_peak=2.0 * ld.magnitude / math.sqrt(m.E * m.rho))
    # the bar's own section-mean tension (momentum balance): where it first reached sigma_t, and its peak
    P, xc, t = _array(d, "sections/momentum"), _array(d, "sections/x"), _array(d, "time")
    if P is not None and xc is not None and t is not None and m.tensile_strength is not None:
        sig = section_stress(t, P, math.pi * g.diameter**2 / 4.0, smooth=g.diameter / c)
        ft = first_tension(t, xc, sig, m.tensile_strength, x_free=x_free)
        out.update(section_spall_distance=ft["distance"], section_spall_time=ft["time"], section_peak_tension=ft["peak"])
    return out
