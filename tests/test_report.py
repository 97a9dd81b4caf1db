"""Tests of common.io.report on synthetic runs written through ResultFile with known signals."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.io.report import make_plots, make_report, summarize, write_summary
from common.io.results import ResultFile, write_run_index

DT = 1e-7            # s
N = 4000             # samples
C = 5000.0           # m/s, wave speed of the synthetic bar
SIGMA = 25           # samples, Gaussian pulse width
T_INC = 400          # samples, incident peak at I
NOISE = 1e-3         # m/s, std of the seeded white noise on every checkpoint signal

# Geometry consistent with the lags: I at x = 0, bridging zone centred at 0.275 m, T at 0.35 m:
# tau_T = 0.35 m / C = 700 samples, tau_R = 2 * 0.275 m / C = 1100 samples.  The pulses are placed at
# non-integer lags (700.3, 1100.7) to exercise the sub-sample refinement.
X_I, X_B0, X_B1, X_T = 0.0, 0.25, 0.30, 0.35
TAU_T, TAU_R = 700.3, 1100.7

# Tolerance of the amplitude ratios: the errors are the noise projected on the pulse
# (NOISE / A / sqrt(sigma sqrt(pi)) ~ 1.5e-4), the sub-sample lag after parabolic refinement
# (~1e-4), and the 5 % cut-off of the windows (~1e-4).  0.01 leaves a margin of more than 10x.
TOL_COEFF = 0.01


def gauss(i: np.ndarray, centre: float, amp: float = 1.0) -> np.ndarray:
    return amp * np.exp(-0.5 * ((i - centre) / SIGMA) ** 2)


def wave_packet(i: np.ndarray, centre: float, amp: float = 1.0) -> np.ndarray:
    """Narrow-band packet: 20-sample carrier under a Gaussian envelope of 2.5 sigma (about 6 visible cycles)."""
    x = i - centre
    return amp * np.exp(-0.5 * (x / (2.5 * SIGMA)) ** 2) * np.sin(2 * np.pi * x / 20.0)


def front(i: np.ndarray, centre: float, amp: float = 1.0) -> np.ndarray:
    """Smooth step (10-sample tanh front) with a decaying ringing behind it, like a DEM step front."""
    x = i - centre
    ring = 0.08 * np.exp(-np.clip(x, 0, None) / 40.0) * np.sin(2 * np.pi * x / 15.0) * (x > 0)
    return amp * (0.5 * (1 + np.tanh(x / 10.0)) + ring)


def smoothstep(i: np.ndarray, a: float, b: float) -> np.ndarray:
    s = np.clip((i - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


def write_solver(path: Path, role: str, model: str, names, positions, vel, energies: dict,
                 fields: dict | None = None, dim: int = 1) -> None:
    n = vel.shape[0]
    with ResultFile(path, role, {"run_id": "synthetic", "dt": DT, "n_steps": n, "model": model, "dim": dim}) as rf:
        rf.static("checkpoints/names", list(names))
        rf.static("checkpoints/position", np.asarray(positions, float))
        if fields:
            rf.static("fields/x", fields["x"])
            rf.series("fields/time")
            rf.series("fields/u", shape=fields["x"].shape)
            rf.series("fields/v", shape=fields["x"].shape)
        rf.series("time")
        rf.series("step", dtype="i8")
        rf.series("checkpoints/velocity", shape=(vel.shape[1],))
        rf.series("checkpoints/displacement", shape=(vel.shape[1],))
        for name in energies:
            rf.series(f"energy/{name}")
        rf.start()
        disp = np.cumsum(vel, axis=0) * DT
        for k in range(n):
            rf.append("time", k * DT)
            rf.append("step", k)
            rf.append("checkpoints/velocity", vel[k])
            rf.append("checkpoints/displacement", disp[k])
            for name, series in energies.items():
                if k < len(series):                     # shorter series: like a writer killed mid-flush
                    rf.append(f"energy/{name}", series[k])
        if fields:
            for j, tf in enumerate(fields["time"]):
                rf.append("fields/time", tf)
                rf.append("fields/u", fields["u"][j])
                rf.append("fields/v", fields["v"][j])
        rf.close({"status": "ok", "wall_time_s": 1.5})


def write_interface(path: Path, residual: np.ndarray, cond_a: float) -> None:
    n = residual.size
    with ResultFile(path, "interface", {"run_id": "synthetic", "dt": DT, "n_steps": n, "cond_A": cond_a,
                                        "n_mediator": 11, "h_B": 5e-3, "l": 5e-2, "L_B": 5e-2}) as rf:
        for name in ("time", "residual", "residual_before", "lambda_norm"):
            rf.series(name)
        rf.series("step", dtype="i8")
        rf.start()
        for k in range(n):
            rf.append("time", k * DT)
            rf.append("step", k)
            rf.append("residual", residual[k])
            rf.append("residual_before", 100 * residual[k])
            rf.append("lambda_norm", 1.0)


def fields_1d(x0: float, x1: float, npts: int) -> dict:
    x = np.linspace(x0, x1, npts)
    t = np.arange(0, N, 40) * DT
    v = np.exp(-0.5 * ((x[None, :] - C * t[:, None] + 0.05) / 0.01) ** 2)
    return {"x": x, "time": t, "u": np.cumsum(v, axis=0) * 40 * DT, "v": v}


def packet_signals(r_v: float, t_v: float, echo: bool = True, seed: int = 7, shape=gauss):
    """Velocity at I (incident + reflected [+ far-end echo]) and at T (transmitted [+ its echo])."""
    rng = np.random.default_rng(seed)
    i = np.arange(N, dtype=float)
    v_i = shape(i, T_INC) + shape(i, T_INC + TAU_R, r_v)
    v_t = shape(i, T_INC + TAU_T, t_v)
    if echo:   # waves coming back from the far ends of the bar, later and larger than the reflection
        v_i += shape(i, T_INC + 2600.0, 0.35)
        v_t += shape(i, T_INC + 2100.0, 0.4)
    return v_i + rng.normal(0, NOISE, N), v_t + rng.normal(0, NOISE, N)


def packet_energies():
    """Energy exchange with known final fractions: reflected 0.30, transmitted 0.55, trapped 0.06 + 0.04.

    E0 = 1 J initial kinetic + internal, no external work, 5 % lost -> energy_drift = 0.05 exactly.
    """
    i = np.arange(N, dtype=float)
    s = smoothstep(i, 800, 1800)               # exactly 0 at the start, exactly 1 at the end
    dem_pure, dem_ov = 1.0 - 0.70 * s, 0.06 * s
    cnem_pure, cnem_ov = 0.55 * s, 0.04 * s
    dem = {"kinetic": 0.5 * (dem_pure + dem_ov), "internal": 0.5 * (dem_pure + dem_ov),
           "external_work": np.zeros(N), "pure": dem_pure, "overlap": dem_ov}
    cnem = {"kinetic": 0.6 * (cnem_pure + cnem_ov), "internal": 0.4 * (cnem_pure + cnem_ov),
            "external_work": np.zeros(N), "pure": cnem_pure, "overlap": cnem_ov}
    return dem, cnem


def make_packet_run(run: Path, r_v: float = -0.6, t_v: float = 0.4, geometry: bool = True,
                    echo: bool = True, shape=gauss) -> Path:
    v_i, v_t = packet_signals(r_v, t_v, echo=echo, shape=shape)
    rng = np.random.default_rng(11)
    dem_e, cnem_e = packet_energies()
    dem_vel = np.stack([v_i, 0.5 * v_i], axis=1)
    write_solver(run / "dem.h5", "dem", "coupled", ["DemCheckPoint", "Shared"], [X_I, 0.26], dem_vel, dem_e,
                 fields=fields_1d(-0.1, 0.30, 120))
    cnem_vel = np.stack([v_t, 0.5 * v_i], axis=1)
    write_solver(run / "cnem.h5", "cnem", "coupled", ["CnemCheckPoint", "Shared"], [X_T, 0.26], cnem_vel, cnem_e,
                 fields=fields_1d(0.25, 0.60, 90))
    residual = 1e-12 * (1 + rng.random(N))
    residual[1234] = 3.5e-10
    write_interface(run / "interface.h5", residual, cond_a=12.5)
    attrs = {"model": "coupled", "source_side": "dem", "load_kind": "packet", "wall_time_s": 4.2,
             "steps": N, "dt": DT}
    if geometry:
        attrs.update(bridge_x0=X_B0, bridge_x1=X_B1)
    scene = '[scene]\nname = "bar1d-packet"\n'
    write_run_index(run, {"dem": "dem.h5", "cnem": "cnem.h5", "interface": "interface.h5"}, scene, attrs)
    return run


# --------------------------------------------------------------------------- packet load


@pytest.mark.parametrize("shape", [gauss, wave_packet], ids=["gaussian", "wave-packet"])
@pytest.mark.parametrize("geometry", [True, False], ids=["with-bridge-attrs", "without-bridge-attrs"])
def test_packet_coefficients_and_fractions(tmp_path, geometry, shape):
    run = make_packet_run(tmp_path / "run", geometry=geometry, shape=shape)
    s = summarize(run)
    # Pulse at I, x 0.4 copy 700.3 samples later at T, x -0.6 copy 1100.7 samples later at I:
    # t = 0.4 and r = -r_v = 0.6 (t + r = 1), whatever the later far-end echoes at I and T.  The
    # wave packet checks that the windows do not end at its zero crossings and that the sign is not
    # taken from a correlation side lobe half a carrier period away.
    assert s["coefficient_method"] == "xcorr"
    assert s["transmission_coefficient"] == pytest.approx(0.4, abs=TOL_COEFF)
    assert s["reflection_coefficient"] == pytest.approx(0.6, abs=TOL_COEFF)
    assert s["coefficient_sum"] == pytest.approx(1.0, abs=2 * TOL_COEFF)
    assert s["transmission_lag_s"] == pytest.approx(TAU_T * DT, abs=0.5 * DT)
    assert s["reflection_lag_s"] == pytest.approx(TAU_R * DT, abs=0.5 * DT)
    assert s["incident_checkpoint"] == "dem:DemCheckPoint" and s["transmitted_checkpoint"] == "cnem:CnemCheckPoint"
    # Energies: built with exact final values (smoothstep reaches exactly 1), so only rounding remains.
    assert s["energy_reference_kind"] == "initial_energy" and s["energy_reference_J"] == pytest.approx(1.0)
    assert s["reflected_energy_fraction"] == pytest.approx(0.30, abs=1e-12)
    assert s["transmitted_energy_fraction"] == pytest.approx(0.55, abs=1e-12)
    assert s["trapped_energy_fraction"] == pytest.approx(0.10, abs=1e-12)
    assert s["energy_fraction_sum"] == pytest.approx(0.95, abs=1e-12)
    assert s["energy_drift"] == pytest.approx(0.05, abs=1e-12)     # |0.95 - 1| / max(1, 1)
    assert s["max_constraint_residual"] == pytest.approx(3.5e-10)
    assert s["cond_A"] == 12.5
    assert s["model"] == "coupled" and s["steps"] == N and s["dt"] == DT and s["wall_time_s"] == 4.2
    assert s["status"] == {"dem": "ok", "cnem": "ok", "interface": "ok"}
    assert s["scene"] == "bar1d-packet"
    json.dumps(s, allow_nan=False)                 # JSON-able, no NaN


def test_packet_small_reflection_geometry_window_excludes_echo(tmp_path):
    """r = 0.02 is below the 5 % arrival threshold; the geometric window finds it instead of the 0.35 echo."""
    run = make_packet_run(tmp_path / "run", r_v=-0.02, t_v=0.98, geometry=True)
    s = summarize(run)
    assert s["transmission_coefficient"] == pytest.approx(0.98, abs=TOL_COEFF)
    assert s["reflection_coefficient"] == pytest.approx(0.02, abs=TOL_COEFF)


def test_checkpoint_names_from_run_attrs(tmp_path):
    run = make_packet_run(tmp_path / "run")
    # point the metrics at the "Shared" checkpoints (0.5 v_I in both models): the same signal -> t = 0.5
    s0 = summarize(run)
    write_run_index(run, {"dem": "dem.h5", "cnem": "cnem.h5", "interface": "interface.h5"}, "",
                    {"model": "coupled", "source_side": "dem", "load_kind": "packet",
                     "incident_checkpoint": "DemCheckPoint", "transmitted_checkpoint": "Shared"})
    s = summarize(run)
    assert s["transmitted_checkpoint"] == "cnem:Shared"
    assert s["transmission_coefficient"] == pytest.approx(0.5, abs=TOL_COEFF)
    assert s["transmission_lag_s"] == pytest.approx(0.0, abs=0.5 * DT)
    assert s0["transmitted_checkpoint"] == "cnem:CnemCheckPoint"


# --------------------------------------------------------------------------- step load, source on the cnem side


def make_step_run(run: Path, r_v: float = -0.6, geometry: bool = True) -> Path:
    rng = np.random.default_rng(5)
    i = np.arange(N, dtype=float)
    v0 = 2.0
    v_i = front(i, 300, v0) + front(i, 300 + TAU_R, r_v * v0)        # plateau 2.0, then 2.0 (1 + r_v)
    v_t = front(i, 300 + TAU_T, (1 + r_v) * v0)                     # plateau 2.0 (1 + r_v)
    v_i += rng.normal(0, NOISE, N)
    v_t += rng.normal(0, NOISE, N)
    # energies: no initial energy, external work 2 J on the cnem side; 1 % of it lost at the end
    s = smoothstep(i, 300, 3000)
    work = 2.0 * s
    cnem_pure, cnem_ov, dem_ov = 0.8 * s, 0.1 * s, 0.1 * s
    dem_pure = 0.99 * work - cnem_pure - cnem_ov - dem_ov            # 0.98 J at the end
    cnem = {"kinetic": 0.5 * (cnem_pure + cnem_ov), "internal": 0.5 * (cnem_pure + cnem_ov),
            "external_work": work, "pure": cnem_pure, "overlap": cnem_ov}
    dem = {"kinetic": 0.5 * (dem_pure + dem_ov), "internal": 0.5 * (dem_pure + dem_ov),
           "external_work": np.zeros(N), "pure": dem_pure, "overlap": dem_ov}
    write_solver(run / "cnem.h5", "cnem", "coupled", ["CnemCheckPoint"], [X_I], v_i[:, None], cnem)
    write_solver(run / "dem.h5", "dem", "coupled", ["DemCheckPoint"], [X_T], v_t[:, None], dem)
    write_interface(run / "interface.h5", np.full(N, 2e-11), cond_a=3.0)
    attrs = {"model": "coupled", "source_side": "cnem", "load_kind": "step", "steps": N, "dt": DT,
             "wall_time_s": 2.0}
    if geometry:
        attrs.update(bridge_x0=X_B0, bridge_x1=X_B1)
    write_run_index(run, {"dem": "dem.h5", "cnem": "cnem.h5", "interface": "interface.h5"}, "", attrs)
    return run


@pytest.mark.parametrize("geometry", [True, False], ids=["with-bridge-attrs", "without-bridge-attrs"])
def test_step_load_plateaus_and_work_reference(tmp_path, geometry):
    s = summarize(make_step_run(tmp_path / "step", geometry=geometry))
    # plateau means: v_inc = 2.0, v_I2 = 0.8 -> r_v = -0.6, r = 0.6; v_tr = 0.8 -> t = 0.4.  The
    # tolerance covers the residue of the ringing (< 2.5 % amplitude in flat parts, averaging out).
    assert s["coefficient_method"] == "plateau"
    assert s["transmission_coefficient"] == pytest.approx(0.4, abs=TOL_COEFF)
    assert s["reflection_coefficient"] == pytest.approx(0.6, abs=TOL_COEFF)
    assert s["incident_amplitude_m_per_s"] == pytest.approx(2.0, abs=0.02)
    assert s["incident_checkpoint"] == "cnem:CnemCheckPoint"
    # E_ref = external work at the end = 2 J (no initial energy); source is cnem.
    assert s["energy_reference_kind"] == "external_work" and s["energy_reference_J"] == pytest.approx(2.0)
    # where the energy sits at the end, under its own name: no reflection measure for a step load
    fe = s["final_energy_fractions"]
    assert fe["cnem"] == pytest.approx(0.8 / 2.0, abs=1e-12) and fe["dem"] == pytest.approx(0.98 / 2.0, abs=1e-12)
    assert fe["overlap"] == pytest.approx(0.2 / 2.0, abs=1e-12)
    assert s["reflected_energy_fraction"] is None and s["energy_fraction_sum"] is None
    # total = 0.99 W - W = -0.01 W: max |total - 0| = 0.02 J over max(|0|, max mech = 1.98 J)
    assert s["energy_drift"] == pytest.approx(0.02 / 1.98, rel=1e-9)
    assert s["max_constraint_residual"] == pytest.approx(2e-11) and s["cond_A"] == 3.0


def test_step_load_without_reflection_plateau(tmp_path):
    """No second plateau (r = 0) and no geometry: falls back to the cross-correlation of dv/dt.

    The tolerance on r is wider (0.05): dv/dt of the synthetic ringing behind the front (8 % in v,
    ~70 % of the front's dv/dt) decays into the reflected window, which the plateau means averaged out.
    """
    s = summarize(make_step_run(tmp_path / "step", r_v=0.0, geometry=False))
    assert s["coefficient_method"] == "xcorr_derivative"
    assert s["transmission_coefficient"] == pytest.approx(1.0, abs=TOL_COEFF)
    assert s["reflection_coefficient"] == pytest.approx(0.0, abs=0.05)
    # with the bridging zone known the plateaus are split at the expected reflection time: r = 0 exactly
    s = summarize(make_step_run(tmp_path / "step_geo", r_v=0.0, geometry=True))
    assert s["coefficient_method"] == "plateau"
    assert s["reflection_coefficient"] == pytest.approx(0.0, abs=TOL_COEFF)


# --------------------------------------------------------------------------- reference runs, missing data


def test_truncated_and_half_written_series(tmp_path):
    """Series of unequal length and a NaN-filled last row (as a killed writer may leave) are tolerated."""
    run = tmp_path / "crashed"
    i = np.arange(N, dtype=float)
    vel = gauss(i, T_INC)[:, None]
    dem_e, cnem_e = packet_energies()
    dem_e = {k: v[: N - 7] for k, v in dem_e.items()}          # dem energies lag behind its "time"
    cnem_e = {k: v.copy() for k, v in cnem_e.items()}
    cnem_e["kinetic"][-1] = np.nan                              # half-written last row of cnem
    write_solver(run / "dem.h5", "dem", "coupled", ["DemCheckPoint"], [X_I], vel, dem_e)
    write_solver(run / "cnem.h5", "cnem", "coupled", ["CnemCheckPoint"], [X_T], 0.4 * vel, cnem_e)
    write_run_index(run, {"dem": "dem.h5", "cnem": "cnem.h5", "interface": "interface.h5"}, "",
                    {"model": "coupled", "source_side": "dem", "load_kind": "packet"})
    s = summarize(run)                                          # interface file never written
    assert s["missing_roles"] == ["interface"] and s["max_constraint_residual"] is None
    # the common samples end at N - 8; the smoothstep is already 1 there, so the fractions are unchanged
    assert s["reflected_energy_fraction"] == pytest.approx(0.30, abs=1e-12)
    assert s["transmitted_energy_fraction"] == pytest.approx(0.55, abs=1e-12)
    assert s["energy_drift"] == pytest.approx(0.05, abs=1e-12)
    json.dumps(s, allow_nan=False)
    assert len(make_plots(run)) == 3                            # no residual (no interface), no fields


def test_reference_run_dem_only(tmp_path):
    run = tmp_path / "ref"
    v_i, _ = packet_signals(-0.6, 0.4)
    dem_e, _ = packet_energies()
    del dem_e["pure"], dem_e["overlap"]
    write_solver(run / "dem.h5", "dem", "dem", ["DemCheckPoint"], [X_I], v_i[:, None], dem_e, dim=3)
    write_run_index(run, {"dem": "dem.h5"}, "", {"model": "dem", "source_side": "dem", "load_kind": "packet"})
    s = summarize(run)
    for key in ("reflected_energy_fraction", "transmitted_energy_fraction", "trapped_energy_fraction",
                "reflection_coefficient", "transmission_coefficient", "max_constraint_residual", "cond_A"):
        assert s[key] is None, key
    assert s["energy_drift"] == pytest.approx(0.70 - 0.06, abs=1e-12)   # dem alone loses what cnem gained
    assert s["steps"] == N and s["dt"] == DT and s["wall_time_s"] == 1.5     # from the dem file
    plots = make_plots(run)
    assert sorted(p.name for p in plots) == ["checkpoint_displacement.png", "checkpoint_velocity.png",
                                             "energy.png"]


def test_missing_run_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing_run"):
        summarize(tmp_path / "missing_run")
    with pytest.raises(FileNotFoundError, match="missing_run"):
        make_plots(tmp_path / "missing_run")


# --------------------------------------------------------------------------- plots


def _assert_png_not_blank(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 15_000, f"{path.name}: {path.stat().st_size} bytes"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500
    rgb = img[..., :3]
    non_white = np.mean(np.any(rgb < 0.95, axis=-1))
    assert non_white > 0.03, f"{path.name}: only {non_white:.1%} non-white pixels"
    assert rgb.std() > 0.05


def test_make_plots_and_report(tmp_path):
    run = make_packet_run(tmp_path / "run")
    paths = make_plots(run)
    names = sorted(p.name for p in paths)
    assert names == ["checkpoint_displacement.png", "checkpoint_velocity.png", "constraint_residual.png",
                     "energy.png", "spacetime_velocity.png"]
    for p in paths:
        assert p.parent == run / "report"
        _assert_png_not_blank(p)
    # the space-time diagram is mostly coloured (the field covers the axes)
    import matplotlib.image as mpimg
    img = mpimg.imread(run / "report" / "spacetime_velocity.png")[..., :3]
    assert np.mean(np.ptp(img, axis=-1) > 0.1) > 0.02      # saturated (red/blue) pixels present

    out = tmp_path / "elsewhere"
    rep = make_report(run, out)
    assert rep["summary"] == out / "summary.json"
    loaded = json.loads(rep["summary"].read_text())
    assert loaded["transmission_coefficient"] == pytest.approx(0.4, abs=TOL_COEFF)
    assert len(rep["plots"]) == 5 and all(p.parent == out for p in rep["plots"])
    assert write_summary(run) == run / "summary.json"
