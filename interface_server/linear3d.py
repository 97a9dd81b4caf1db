"""Linear analysis of a 3D scene, coupled or not: the static response and the fundamental frequency.

The engines the processes use (:func:`interface_server.local.build_engines`) are linearised about
their reference state and assembled into one system, no time stepping:

- the CNEM's weighted stiffness and masses (``CnemBeam3D.K``, ``.mass``), 3 dofs per node;
- the DEM's bond stiffness weighted by the bonds' alpha_D (:func:`dem_solver.bonds.assemble_stiffness`)
  and its weighted masses and inertias, 6 dofs per particle (translation, rotation);
- in a coupled scene, the interface's operators (:class:`interface_server.coupling3d.Coupler3D`,
  the same mediator, quadrature and H1 term) as the displacement constraint C_C u_C = c_D u_D
  that the velocity constraint keeps from rest.

The static problem is the saddle point [K C^T; C 0] [u; mu] = [f; 0] (one sparse LU), the free-end
probe that of the model owning the free end (each engine's own: the DEM's face points, the CNEM's
area-weighted face; the rotation about x for a torque); the fundamental frequency is the largest
eigenvalue of M^1/2 S M^1/2, S the constrained static compliance (the same LU), the mode with the
largest participation along the load (a rigid translation, or the rigid rotation about x). A
static solve separates stiffness from dynamics: a time-domain run's ``u_mean`` and ``f0`` are
these after several periods (docs/bending.md: within 0.15 % on validation-bending).

``python -m interface_server.linear3d SCENE [--set key=value ...]`` prints the coupled model's
figures beside its full CNEM, the full CNEM of its own node layout and (``--dem``) its full DEM;
``--study`` runs the bending beam's sweeps of docs/bending.md (:func:`bending_study`) and draws them.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from common.errors import SceneError
from common.io.scene import Scene, load_scene
from common.numerics.beam_theory import scene_theory
from interface_server.coupling import SideData
from interface_server.coupling3d import Circle, make_coupler
from interface_server.local import build_engines
from interface_server.server import build_coupler

_LOAD_AXIS = {"step": 0, "transverse": 1, "torque": None}    # None: the rotation about x


@dataclass
class LinearSystem:
    """K (csr), M (diagonal) and f of all models' dofs, the constraint C (csr, None uncoupled) and
    ``free`` (bool) the dofs not clamped; ``offsets`` of each model's block."""

    K: sp.csr_matrix
    M: np.ndarray
    f: np.ndarray
    C: sp.csr_matrix | None
    free: np.ndarray
    offsets: dict
    engines: dict
    n_mediator: int = 0


def _dem_block(d):
    from dem_solver.bonds import assemble_stiffness
    from dem_solver.integrator import generalized_mass
    s = d.state
    K = assemble_stiffness(d.bonds, d.x0, s.n, weight=d.w_bond).tocsr()
    M = generalized_mass(s, mass=d.wmass, inertia=d.winertia)
    f = np.zeros((s.n, 6))
    mag = d.scene.load.magnitude
    f[d.loaded, :3] = mag * d.load_dir * d.w_particle[d.loaded, None]      # as Beam3D._load_rows
    f[d.loaded, 3:] = mag * d.load_couple * d.w_particle[d.loaded, None]   # the face points' couples
    return K, M, f.reshape(-1), np.repeat(~d.clamped, 6)


def _cnem_block(c):
    f = np.zeros_like(c.x0)
    if c.loaded.size:
        f[c.loaded] = c.scene.load.magnitude * c.load_dir
    return c.K.tocsr(), c.mass.copy(), f.reshape(-1), ~c.fixed


def assemble(scene: Scene, engines: dict | None = None, coupler_options: dict | None = None) -> LinearSystem:
    """The scene's linear system from its engines (built when not given); ``coupler_options`` (e.g.
    ``h1="strain"``, ``quadrature="scni"``) go to :class:`~interface_server.coupling3d.Coupler3D`
    beside the scene's own settings (the interface process uses none)."""
    if scene.load.kind not in _LOAD_AXIS:
        raise SceneError("load.kind", scene.load.kind, "step, transverse or torque for the linear analysis")
    e = engines or build_engines(scene)
    blocks, offsets, o = [], {}, 0
    for name, make in (("cnem", _cnem_block), ("dem", _dem_block)):
        if name in e:
            blocks.append(make(e[name]))
            offsets[name] = o
            o += blocks[-1][0].shape[0]
    K = sp.block_diag([b[0] for b in blocks], format="csr")
    M, f, free = (np.concatenate([b[i] for b in blocks]) for i in (1, 2, 3))
    C, n_med = None, 0
    if scene.model == "coupled":
        c, d = e["cnem"], e["dem"]
        sides = {r: SideData.from_message(r, x.bridge_description()) for r, x in e.items()}
        if coupler_options:
            cs = scene.coupling
            cp = make_coupler(sides["cnem"], sides["dem"], scene.bridge, cs.h_B, cs.junction_length, 1.0,
                              section=Circle(0.5 * scene.geometry.diameter), **coupler_options)
        else:
            cp = build_coupler(scene, sides["cnem"], sides["dem"], 1.0)   # dt scales A only, not C
        Cc, Cd = cp.C_C.tocoo(), cp.c_D.tocoo()                       # bridge dofs, node-major (3 per id)
        cols = [offsets["cnem"] + 3 * c.bridge[Cc.col // 3] + Cc.col % 3,
                offsets["dem"] + 6 * d.bridge[Cd.col // 3] + Cd.col % 3]   # DEM translations only
        C = sp.csr_matrix((np.concatenate([Cc.data, -Cd.data]), (np.concatenate([Cc.row, Cd.row]),
                           np.concatenate(cols))), shape=(cp.C_C.shape[0], o))
        n_med = cp.n_mediator
    return LinearSystem(K=K, M=M, f=f, C=C, free=free, offsets=offsets, engines=e, n_mediator=n_med)


def _node_order(ls: LinearSystem) -> np.ndarray:
    """All dofs in a geometric nested-dissection order of the models' nodes (CNEM nodes and DEM
    particles, the graph of K's sparsity collapsed to nodes; each node's dofs kept together), as
    :mod:`dem_solver.linear` orders its beams (:func:`dem_solver.calibration.nested_dissection`)."""
    from dem_solver.calibration import nested_dissection
    pos, node, first = [], [], 0
    for name, o in sorted(ls.offsets.items(), key=lambda kv: kv[1]):
        e = ls.engines[name]
        per = 6 if name == "dem" else 3
        pos.append(e.x0)
        node.append(first + np.repeat(np.arange(e.n_dofs), per))
        first += e.n_dofs
    pos, node = np.vstack(pos), np.concatenate(node)
    Kc = ls.K.tocoo()
    a, b = node[Kc.row], node[Kc.col]
    keep = a < b
    pairs = np.unique(np.column_stack([a[keep], b[keep]]), axis=0)
    order = nested_dissection(pos, pairs)
    starts = np.concatenate([[0], np.cumsum(np.bincount(node, minlength=first))])
    return np.concatenate([np.arange(starts[k], starts[k + 1]) for k in order])


class _Solver:
    """The constrained static solve u = S b on the free dofs: one sparse LU of the saddle point
    [K C^T; C 0], K Jacobi-scaled (the DEM's rotations and translations have stiffnesses ~R^2 apart)
    and C's rows normalised, ordered by nested dissection of the nodes with the multipliers last
    (:func:`_node_order`) and factorised in SuperLU's symmetric mode, diagonal pivots preferred down
    to 1e-3 of the column (the coupled DEM floats, held by the constraint only: its K has the 6
    rigid modes, whose pivots the threshold moves to the constraint's rows). Measured on the
    14 500-dof CNEM of h_C = 2 mm: 23 s (48 M factor entries; SuperLU's minimum degree on A^T + A:
    22 s) where the default column order took 200 s; on the default coupled validation-bending the
    static tip equals the default order's to 1e-12."""

    def __init__(self, ls: LinearSystem):
        order = _node_order(ls)
        self.fi = order[ls.free[order]]
        Kf = ls.K[self.fi][:, self.fi]
        self.d = 1.0 / np.sqrt(Kf.diagonal())
        D = sp.diags(self.d)
        A = (D @ Kf @ D).tocsr()
        self.m = 0
        if ls.C is not None:
            Cf = (ls.C[:, self.fi] @ D).tocsr()
            rn = np.sqrt(np.asarray(Cf.multiply(Cf).sum(axis=1)).ravel())
            Cs = (sp.diags(1.0 / rn) @ Cf).tocsr()
            self.m = Cs.shape[0]
            A = sp.bmat([[A, Cs.T], [Cs, None]], format="csc")
        self._lu = spla.splu(sp.csc_matrix(A), permc_spec="NATURAL", diag_pivot_thresh=1e-3,
                             options=dict(SymmetricMode=True))

    def __call__(self, b: np.ndarray) -> np.ndarray:
        x = self._lu.solve(np.concatenate([self.d * b, np.zeros(self.m)]))
        return self.d * x[: self.fi.size]


def _probe(ls: LinearSystem, u: np.ndarray, axis: int | None) -> float:
    """Free-end response along the load by the owning engine's own probe: the mean displacement's
    component ``axis`` (m), or (``axis`` None) the rotation about x (rad)."""
    d = ls.engines.get("dem")
    if d is not None and d.free_end:
        from common.numerics.sampling import section_rotation
        o = ls.offsets["dem"]
        u6 = u[o:o + 6 * d.state.n].reshape(-1, 6)[d.loaded]
        uf = u6[:, :3] + np.cross(u6[:, 3:], d._arm)      # Beam3D.free_end_response, linearised
        return section_rotation(d.x0[d.loaded], uf) if axis is None else float(uf.mean(axis=0)[axis])
    c = ls.engines["cnem"]
    o = ls.offsets["cnem"]
    r = c.free_end_response(u[o:o + c.x0.size].reshape(-1, 3))
    return r["free_end/rotation"] if axis is None else float(r["free_end/displacement"][axis])


def _rigid(ls: LinearSystem, axis: int | None) -> np.ndarray:
    """The rigid motion along the load on all dofs: a unit translation along ``axis``, or (None) a
    unit rotation about x (translations e_x x r, and the DEM's rotations e_x)."""
    r = np.zeros(ls.K.shape[0])
    for name, o in ls.offsets.items():
        e = ls.engines[name]
        per = 6 if name == "dem" else 3
        block = r[o:o + per * e.n_dofs].reshape(-1, per)
        if axis is None:
            block[:, 1], block[:, 2] = -e.x0[:, 2], e.x0[:, 1]
            if per == 6:
                block[:, 3] = 1.0
        else:
            block[:, axis] = 1.0
    return r


#: modes computed by default per load: the validation beams' first bending pair (1.6 kHz), then the
#: second pair and torsion (8-9.5 kHz), then the first axial mode (14 kHz)
_MODES = {"transverse": 4, "torque": 8, "step": 10}


def analyse(scene: Scene, engines: dict | None = None, modes: int | None = None,
            coupler_options: dict | None = None) -> dict:
    """``u`` the static free-end response along the load (m, or rad for a torque) and ``f0`` the
    frequency (Hz) of the mode (of the ``modes`` lowest; default by the load, :data:`_MODES`) with
    the largest mass participation along the load (``participation``); ``u_field`` the static
    displacements of all dofs and ``system`` the :class:`LinearSystem`."""
    if modes is None:
        modes = _MODES.get(scene.load.kind, 4)
    ls = assemble(scene, engines, coupler_options)
    solve = _Solver(ls)
    u = np.zeros(ls.K.shape[0])
    u[solve.fi] = solve(ls.f[solve.fi])
    axis = _LOAD_AXIS[scene.load.kind]
    out = {"u": float(_probe(ls, u, axis)), "u_field": u, "system": ls, "n_mediator": ls.n_mediator}
    if modes:
        sq = np.sqrt(ls.M[solve.fi])
        n = solve.fi.size
        op = spla.LinearOperator((n, n), matvec=lambda x: sq * solve(sq * x), dtype=float)
        lam, vec = spla.eigsh(op, k=modes, which="LA", tol=1e-10, v0=np.random.default_rng(1).standard_normal(n))
        rf, Mf = _rigid(ls, axis)[solve.fi], ls.M[solve.fi]
        best = (-1.0, math.nan)
        for j in range(modes):
            phi = vec[:, j] / sq
            part = (phi @ (Mf * rf)) ** 2 / (phi @ (Mf * phi)) / (rf @ (Mf * rf))
            if part > best[0]:
                best = (part, 1.0 / (2.0 * math.pi * math.sqrt(lam[j])))
        out["f0"], out["participation"] = best[1], best[0]
    return out


def _errors(scene: Scene, res: dict) -> dict:
    th = scene_theory(scene)
    tu, tf = th.get("u_mean_timoshenko") or th["u_mean"], th.get("f0_timoshenko") or th["f0"]
    return {"u": res["u"], "f0": res.get("f0"), "du": res["u"] / tu - 1.0,
            "df": (res["f0"] / tf - 1.0) if "f0" in res else None}


def compare(name: str, overrides: list[str], dem: bool = False) -> dict:
    """The coupled scene's static tip and f0 against theory (Timoshenko for bending), beside the
    full CNEM, the full CNEM of the coupled CNEM's own node layout (the beam [0, b1] with the same
    nodes: its relative error, which at a fixed layout barely depends on the length: 4.000 mm layers
    give -3.403 % at 92 mm and -3.411 % at 100 mm on validation-bending) and, with
    ``dem``, the full DEM; with the CNEM subdomain's and the full CNEM's layer spacings."""
    sc = load_scene(name, overrides + ["model=coupled"])
    out = {"coupled": _errors(sc, analyse(sc))}
    full = load_scene(name, overrides + ["model=cnem"])
    r = analyse(full)
    out["cnem"] = _errors(full, r)
    out["cnem"]["spacing_x"] = r["system"].engines["cnem"].nodes.spacing_x
    b1 = sc.cnem_extent[1]
    own = load_scene(name, overrides + ["model=cnem", f"geometry.length={b1!r} m"])
    r = analyse(own)
    out["cnem_own_layout"] = _errors(own, r)
    out["cnem_own_layout"]["spacing_x"] = r["system"].engines["cnem"].nodes.spacing_x
    if dem:
        d = load_scene(name, overrides + ["model=dem"])
        out["dem"] = _errors(d, analyse(d))
    return out


# ---------------------------------------------------------------------- the bending study (docs/bending.md)
#: regions.dem_start (mm) of the layout sweep: the CNEM subdomain [0, dem_start + L_B] gets round(b1 / h_C)
#: layers, 3.91-4.10 mm apart at h_C = 4 mm (76 mm gives b1 = 0.086 m just below 21.5 h_C: 21 layers).
STUDY_DEM_STARTS = (75.0, 76.0, 77.0, 78.0, 80.0, 82.0, 84.0)


def _own_layout(name: str, overrides: list[str], b1: float, cache: dict) -> dict:
    """The full CNEM of the beam [0, b1] with the scene's CNEM settings (the coupled CNEM's nodes), cached."""
    key = (b1, tuple(o for o in overrides if o.startswith("cnem.") or o.startswith("geometry.diameter")))
    if key not in cache:
        sc = load_scene(name, overrides + ["model=cnem", f"geometry.length={b1!r} m"])
        r = analyse(sc)
        cache[key] = dict(_errors(sc, r), spacing_x=r["system"].engines["cnem"].nodes.spacing_x)
    return cache[key]


def _study_case(name: str, label: str, overrides: list[str], cache: dict, coupler_options: dict | None = None) -> dict:
    """One coupled variant: its errors, CNEM layer spacing and mediator size, beside its own-layout CNEM."""
    sc = load_scene(name, overrides + ["model=coupled"])
    r = analyse(sc, coupler_options=coupler_options)
    row = dict(_errors(sc, r), label=label, overrides=overrides, options=coupler_options or {},
               spacing_x=r["system"].engines["cnem"].nodes.spacing_x, n_mediator=r["n_mediator"],
               b1=sc.cnem_extent[1])
    row["own"] = _own_layout(name, overrides, sc.cnem_extent[1], cache)
    return row


def bending_study(name: str = "validation-bending", overrides: list[str] | None = None, log_progress=None) -> dict:
    """The sweeps of docs/bending.md on the scene (default: validation-bending), all static and modal:

    ``full``: its full CNEM and full DEM; ``layout``: the coupled beam for the ``regions.dem_start`` of
    :data:`STUDY_DEM_STARTS` (L_B as in the scene), the CNEM subdomain's layer spacing moving with
    b1; ``coupling``: at the scene's layout, h_B, l, the H1 form, the quadrature and the CNEM's
    stabilisation a, and (with b1 held at dem_start + L_B of the scene + 2 mm, 23 layers of h_C at
    the default) L_B. Every coupled row has ``own``, the full CNEM of its own node layout."""
    ov = list(overrides or [])
    say = log_progress or (lambda msg: None)
    cache: dict = {}
    base = load_scene(name, ov + ["model=coupled"])
    cs = base.coupling
    full = {}
    for model in ("cnem", "dem"):
        sc = load_scene(name, ov + [f"model={model}"])
        r = analyse(sc)
        full[model] = _errors(sc, r)
        if model == "cnem":
            full[model]["spacing_x"] = r["system"].engines["cnem"].nodes.spacing_x
        say(f"full {model}: {full[model]}")
    layout = []
    for ds in STUDY_DEM_STARTS:
        layout.append(_study_case(name, f"dem_start {ds:g} mm", ov + [f"regions.dem_start={ds}mm"], cache))
        say(f"layout {layout[-1]['label']}: {layout[-1]['du']:+.4%}")
    mm = 1e3
    hB, L_B, b1 = cs.h_B * mm, cs.L_B * mm, base.cnem_extent[1] * mm
    variants = [(f"h_B {h:g} mm", [f"coupling.h_B={h}mm"], None) for h in (2.0, 2.5, 3.0, 4.0, 5.0)
                if h <= L_B / 2 + 1e-9]
    variants += [(f"l {f:g} h_B", [f"coupling.l={f * hB}mm"], None) for f in (0.0, 0.5, 2.0)]
    variants += [("H1 strain form", [], {"h1": "strain"}), ("SCNI quadrature", [], {"quadrature": "scni"}),
                 ("Gauss, refined once", [], {"refine": 1})]
    variants += [(f"a = {a:g}", [f"cnem.stabilisation={a}"], None) for a in (0.2, 1.0)]
    b1a = b1 + 2.0
    variants += [(f"L_B {lb:g} mm (b1 {b1a:g} mm)", [f"coupling.L_B={lb}mm", f"regions.dem_start={b1a - lb}mm"], None)
                 for lb in (2 * hB, 10.0, 12.0, 16.0, 20.0) if b1a - lb > 2 * base.cnem.h * mm]
    coupling = []
    for label, o, opts in variants:
        coupling.append(_study_case(name, label, ov + o, cache, opts))
        say(f"coupling {label}: {coupling[-1]['du']:+.4%} (own {coupling[-1]['own']['du']:+.4%})")
    return {"scene": name, "overrides": ov, "full": full, "layout": layout, "coupling": coupling}


def plot_bending_study(res: dict, path) -> None:
    """docs/figures/bending-layers.png: (a, b) the static tip's and f0's errors against Timoshenko over
    the CNEM's layer spacing, coupled and full CNEM (the full DEM's level written on the panel);
    (c, d) each coupling variant's difference from the full CNEM of its own layout."""
    from pathlib import Path
    from common.io.figures import new_figure
    fig = new_figure(12.5, 9.0)
    axs = fig.subplots(2, 2)
    full, lay, rows = res["full"], res["layout"], res["coupling"]
    h = 1e3 * load_scene(res["scene"], res["overrides"] + ["model=cnem"]).cnem.h
    panels = ((axs[0, 0], axs[1, 0], "du", "static tip deflection", "stiffer = lower"),
              (axs[0, 1], axs[1, 1], "df", "first bending frequency f0", "stiffer = higher"))
    for i, (ax, bx, key, what, sense) in enumerate(panels):
        ax.plot([1e3 * r["own"]["spacing_x"] for r in lay], [100 * r["own"][key] for r in lay], "s", mfc="none",
                color="tab:blue", ms=9, label="full CNEM with the coupled CNEM's nodes (the beam [0, b1])")
        ax.plot([1e3 * r["spacing_x"] for r in lay], [100 * r[key] for r in lay], "o", color="tab:red",
                label="coupled (b1 = dem_start + L_B = 85 ... 94 mm)")
        ax.plot([1e3 * full["cnem"]["spacing_x"]], [100 * full["cnem"][key]], "*", color="tab:blue", ms=16,
                label="full CNEM, L = 100 mm (25 layers)")
        for r in lay:
            if abs(r["b1"] - 0.09) < 1e-12:
                ax.annotate("default coupled\n(22 layers on [0, 90 mm])", (1e3 * r["spacing_x"], 100 * r[key]),
                            xytext=(0.45, 0.78 if key == "du" else 0.12), textcoords="axes fraction", fontsize=9,
                            arrowprops={"arrowstyle": "->", "color": "0.3"})
        ax.text(0.22, 0.97 if key == "du" else 0.03,
                f"full DEM (R = 1 mm): {100 * full['dem'][key]:+.2f} %, off the scale",
                transform=ax.transAxes, va="top" if key == "du" else "bottom", fontsize=9, color="tab:green")
        ax.set_xlabel(f"CNEM layer spacing along the axis (mm), h_C = {h:g} mm")
        ax.set_ylabel(f"error against Timoshenko (%)")
        ax.set_title(f"({'ab'[i]}) {what} ({sense})")
        ax.grid(alpha=0.3)
        y = np.arange(len(rows))[::-1]
        bx.axvline(0.0, color="k", lw=0.8)
        bx.plot([100 * (r[key] - r["own"][key]) for r in rows], y, "o", color="tab:red")
        bx.set_yticks(y, [r["label"] for r in rows], fontsize=8)
        bx.set_xlabel(f"coupled minus the CNEM of its own nodes (points of %)\n"
                      f"{'> 0' if key == 'du' else '< 0'}: the coupled beam is softer (its DEM part is)")
        bx.set_title(f"({'cd'[i]}) coupling settings, {what}")
        bx.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8, loc="lower left")
    fig.savefig(Path(path), dpi=100)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m interface_server.linear3d", description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--dem", action="store_true", help="also the full DEM (a linear solve of the whole packing)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--study", metavar="PNG", help="run the bending study (docs/bending.md) and draw it to PNG")
    p.add_argument("--replot", metavar="JSON", help="with --study: draw the study printed earlier by --json")
    a = p.parse_args(argv)
    if a.study:
        if a.replot:
            with open(a.replot) as fh:
                res = json.loads(fh.read().strip().splitlines()[-1])
        else:
            res = bending_study(a.scene, a.set, log_progress=lambda m: print(m, flush=True))
        plot_bending_study(res, a.study)
        if a.json:
            print(json.dumps(res))
        return
    out = compare(a.scene, a.set, dem=a.dem)
    if a.json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        sx = f"  layers {v['spacing_x'] * 1e3:.3f} mm" if "spacing_x" in v else ""
        print(f"{k:16s} u {v['u']:.6g} m ({100 * v['du']:+.2f} %)  f0 {v['f0']:.5g} Hz ({100 * v['df']:+.2f} %){sx}")


if __name__ == "__main__":
    main()
