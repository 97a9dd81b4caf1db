"""Protocol version 2: a hello's bridge weights are checked against the scene's weight law; version 1
(no weights) is still spoken."""
from __future__ import annotations

import numpy as np
import pytest

from common.errors import ProtocolError
from common.io.scene import load_scene
from common.numerics.weights import continuum_weight, side_weight
from common.transport import protocol as P
from interface_server.coupling import SideData
from interface_server.step import check_weights

SMALL = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm", "cnem.h=5mm",
         "coupling.h_B=5mm", "coupling.L_B=10mm", "regions.dem_start=80mm"]


def test_side_weight_is_each_models_law():
    zone, x = (0.08, 0.09), np.array([0.079, 0.08, 0.0825, 0.085, 0.09, 0.0925])
    s = (x - zone[0]) / (zone[1] - zone[0])
    a = side_weight("cnem", x, zone, "cubic", 0.05)
    d = side_weight("dem", x, zone, "cubic", 0.05)
    np.testing.assert_array_equal(a, continuum_weight(np.minimum(s, 1.0), "cubic", 0.05))
    np.testing.assert_array_equal(d, 1.0 - continuum_weight(np.maximum(s, 0.0), "cubic", 0.05))
    # inside the zone the two add up to one (a partition of unity; 1e-15: the round-off of 1 - a); outside,
    # each is its side's 1 or clipped value
    inside = (x >= 0.08) & (x <= 0.09)
    np.testing.assert_allclose(a[inside] + d[inside], 1.0, rtol=0, atol=1e-15)
    assert a[0] == 1.0 and d[-1] == 1.0 and a[-1] == 0.05 and d[0] == pytest.approx(0.05, rel=1e-14)  # 1 - 0.95


@pytest.fixture(scope="module")
def engines():
    from interface_server.local import build_engines

    return load_scene("validation-tension", SMALL), build_engines(load_scene("validation-tension", SMALL))


def test_the_engines_send_the_law_and_a_wrong_one_is_refused(engines):
    scene, eng = engines
    for role in ("dem", "cnem"):
        b = eng[role].bridge_description()
        msg = P.hello(role, "r", b, eng[role].n_dofs, 3)
        P.validate(msg, role, run_id="r")                      # a valid version-2 hello with weights
        side = SideData.from_message(role, b)
        check_weights(role, side, scene)                        # the engines weigh by the law
        wrong = SideData(side.ids, side.positions, side.masses, side.dt_crit,
                         side_weight(role, side.positions[:, 0], scene.bridge, "linear", 0.05))
        with pytest.raises(ProtocolError, match=f"{role}: bridge weights are not the scene's weight law"):
            check_weights(role, wrong, scene)                   # a linear law where the scene says cubic


def test_versions_and_the_weights_field():
    b = {"ids": np.arange(3), "positions": np.zeros((3, 1)), "masses": np.ones(3), "dt_crit": 1e-7}
    v1 = P.hello("dem", "r", b, 10, 1) | {"version": 1}
    assert P.expect(v1, ("hello",), "dem", run_id="r") is v1  # version 1 is still accepted
    assert P.setup(1e-7, 10, (0.0, 1.0), version=1)["version"] == 1  # and answered in its own version
    with pytest.raises(ProtocolError, match="speaks protocol version 4"):
        P.expect(P.hello("dem", "r", b, 10, 1) | {"version": 4}, ("hello",), "dem", run_id="r")
    bad = dict(b, weights=np.array([0.5, 1.2, 0.0]))
    with pytest.raises(ProtocolError, match="'weights'"):
        P.validate(P.hello("dem", "r", bad, 10, 1), "dem", run_id="r")  # a weight outside [0, 1]
