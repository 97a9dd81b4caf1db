"""The run summary as a person reads it: each quantity named, in engineering units, next to its
theory with the deviation in %, and only what the scene defines.

``format_summary(summary)`` takes :func:`common.io.report.summarize`'s dict (the JSON of
``bdcouple report --json``, which keeps every key, None where undefined) and returns lines:
a 3D beam's free-end time mean and fundamental frequency against beam theory; a 1D coupled
wave's reflection and transmission; a fracture run's broken bonds and spall plane against the
1D theory; the energy drift with its definition; the bridging constraint; steps and wall time.
"""
from __future__ import annotations

import math
from typing import Any

ENERGY_DRIFT_DEFINITION = ("max_t |E(t) - E(0)| / E_scale, E = kinetic + internal - external work summed over "
                           "the models, E_scale = max(|E(0)|, max_t (kinetic + internal))")


def _ok(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def deviation(value: Any, reference: Any) -> str:
    """'+1.13 %' (value against reference), or '' when either is missing or the reference is 0."""
    if not (_ok(value) and _ok(reference)) or reference == 0:
        return ""
    return f"{100.0 * (value / reference - 1.0):+.2f} %"


def engineering(value: float, unit: str) -> str:
    """A length in m, an angle in rad, a time in s with the SI prefix that reads best (4 significant digits)."""
    if not _ok(value):
        return "–"
    a = abs(value)
    for factor, prefix in ((1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n")):
        if a >= factor:
            return f"{value / factor:.4g} {prefix}{unit}"
    return f"{value / 1e-9:.4g} n{unit}" if a > 0 else f"0 {unit}"


def _beam_lines(s: dict) -> list[str]:
    response = s.get("response")
    if response is None or not _ok(s.get("u_mean")):
        return []
    unit = "rad" if response == "rotation" else "m"
    timo = _ok(s.get("theory_u_mean_timoshenko"))
    th_u = s["theory_u_mean_timoshenko"] if timo else s.get("theory_u_mean")
    th_f = s.get("theory_f0_timoshenko") if timo else s.get("theory_f0")
    which = "Timoshenko" if timo else "beam theory"
    periods = s.get("u_mean_periods")
    lines = [f"  free end, {response} (time mean over {periods} periods of f0):" if periods else
             f"  free end, {response} (time mean):"]
    lines.append(f"    u_mean {engineering(s['u_mean'], unit):>12}   {which} {engineering(th_u, unit):>12}   "
                 f"{deviation(s['u_mean'], th_u)}")
    if _ok(s.get("f0")):
        lines.append(f"    f0     {s['f0']:>9.2f} Hz   {which} {th_f:>9.2f} Hz   {deviation(s['f0'], th_f)}"
                     if _ok(th_f) else f"    f0     {s['f0']:>9.2f} Hz")
    if timo and _ok(s.get("theory_u_mean")):
        lines.append(f"    (Euler-Bernoulli: {engineering(s['theory_u_mean'], unit)}, {s['theory_f0']:.2f} Hz)")
    return lines


def _wave_lines(s: dict) -> list[str]:
    out = []
    r, t = s.get("reflection_coefficient"), s.get("transmission_coefficient")
    if _ok(r) or _ok(t):
        parts = []
        if _ok(r):
            parts.append(f"reflection r = {r:.4f} (stress, reflected / incident)")
        if _ok(t):
            parts.append(f"transmission t = {t:.4f} (velocity)")
        if _ok(s.get("coefficient_sum")):
            parts.append(f"t + r = {s['coefficient_sum']:.4f}")
        out.append("  wave at the bridging zone: " + ", ".join(parts))
    fr = [s.get(k) for k in ("reflected_energy_fraction", "transmitted_energy_fraction", "trapped_energy_fraction")]
    if all(_ok(v) for v in fr):
        out.append(f"  energy of the packet: reflected {100 * fr[0]:.3f} %, transmitted {100 * fr[1]:.3f} %, "
                   f"trapped in the zone {100 * fr[2]:.3f} %")
    return out


def _fracture_lines(s: dict) -> list[str]:
    out = []
    if s.get("fracture_note"):
        out.append(f"  fracture: {s['fracture_note']}")
    if _ok(s.get("broken_bonds")):
        first = s.get("first_failure_time")
        out.append(f"  broken bonds {int(s['broken_bonds'])}" +
                   (f", the first at {engineering(first, 's')}" if _ok(first) else ""))
    d, th = s.get("spall_distance"), s.get("theory_spall_distance")
    if _ok(d):
        t, tt = s.get("spall_time"), s.get("theory_spall_time")
        line = f"  spall plane {engineering(d, 'm')} from the free face at {engineering(t, 's')}"
        if _ok(th):
            line += (f"; 1D theory {engineering(th, 'm')} at {engineering(tt, 's')} "
                     f"({deviation(d, th)}, {deviation(t, tt)})")
        out.append(line)
    if s.get("crack_in_zone_note"):
        out.append(f"  {s['crack_in_zone_note']} (from {engineering(s.get('crack_in_zone_time'), 's')})")
    return out


def _present(s: dict, items) -> list[str]:
    """Each (key, format) whose value is a finite number, formatted (format None: the time step)."""
    return [(f"dt {engineering(s[k], 's')}" if fmt is None else fmt.format(s[k])) for k, fmt in items if _ok(s.get(k))]


def format_summary(s: dict) -> list[str]:
    """The lines of the summary (module doc); nothing for a key the run does not define."""
    lines = _beam_lines(s) + _wave_lines(s) + _fracture_lines(s)
    if _ok(s.get("energy_drift")):
        lines.append(f"  energy drift {s['energy_drift']:.3g}  ({ENERGY_DRIFT_DEFINITION})")
    fe = s.get("final_energy_fractions")
    if s.get("model") == "coupled" and fe and all(_ok(v) for v in fe.values()):
        names = {"dem": "DEM", "cnem": "CNEM", "overlap": "bridging zone"}
        lines.append("  energy at the end, of the external work: "
                     + ", ".join(f"{names.get(k, k)} {100 * v:.2f} %" for k, v in fe.items()))
    if s.get("model") == "coupled":
        parts = _present(s, (("max_constraint_residual", "max residual {:.3g} m/s"), ("cond_A", "cond(A) {:.4g}")))
        if parts:
            lines.append("  bridging constraint: " + ", ".join(parts))
    tail = [f"{s['steps']} steps"] if s.get("steps") is not None else []
    tail += _present(s, (("dt", None), ("wall_time_s", "wall time {:.1f} s")))
    if tail:
        lines.append("  " + ", ".join(tail))
    return lines
