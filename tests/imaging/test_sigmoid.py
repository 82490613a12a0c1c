"""The sigmoid solver against the thesis's tables (III.6, III.7, V.1) and eqs. 3.20-3.23."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cans.config.errors import InputError
from cans.config.imaging import SegmentationConfig
from cans.imaging.sigmoid import SigmoidParams, solve_sigmoid


def _s(x, C, P, Z, Omega, L):
    """Eq. 3.19 written out independently of the module."""
    with np.errstate(over="ignore"):  # P e^(...) -> inf is the limit S -> -C Z, not an error
        return C * (1.0 / (1.0 + P * np.exp(-Omega * (np.asarray(x, float) - L / 2.0))) - Z)


def test_xyz_row_of_tables_iii7_and_v1_in_millimetres():
    p = solve_sigmoid(120.0, 400.0, 500.0)
    # Table III.7, four digits
    assert (round(p.C, 4), round(p.P, 4), round(p.Z, 4), round(p.Omega, 4)) == (
        1.0638,
        1.2094,
        0.0245,
        0.0140,
    )
    # Table V.1 prints five digits
    assert round(p.C, 5) == 1.06384
    assert round(p.P, 5) == 1.20941
    assert round(p.Z, 5) == 0.02453
    assert round(p.Omega, 5) == 0.01397
    assert p.L == 500.0


def test_metres_scale_only_omega():
    mm = solve_sigmoid(120.0, 400.0, 500.0)
    m = solve_sigmoid(0.12, 0.4, 0.5)
    assert m.C == pytest.approx(mm.C, rel=1e-9)
    assert m.P == pytest.approx(mm.P, rel=1e-9)
    assert m.Z == pytest.approx(mm.Z, rel=1e-9)
    assert m.Omega == pytest.approx(1000.0 * mm.Omega, rel=1e-9)  # 1/m = 1000 x 1/mm
    # the same curve: S_m(x / 1000) == S_mm(x)
    x = np.linspace(0, 500, 11)
    np.testing.assert_allclose(m(x / 1000.0), mm(x), atol=1e-12)


@pytest.mark.parametrize(
    "levels",
    [
        (120.0, 400.0, 500.0),
        (0.12, 0.4, 0.5),
        (30.0, 150.0, 180.0),
        (10.0, 150.0, 200.0),
        (20.0, 150.0, 200.0),
        (1.0, 2.0, 3.0),
        (0.002, 0.01, 0.05),
        (5.0, 60.0, 255.0),
    ],
)
def test_four_conditions_hold_to_1e9(levels):
    noise, sat, L = levels
    p = solve_sigmoid(noise, sat, L)
    got = _s([0.0, noise, sat, L], p.C, p.P, p.Z, p.Omega, p.L)
    np.testing.assert_allclose(got, [0.0, 0.1, 0.9, 1.0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(p.residuals(noise, sat), 0.0, atol=1e-9)
    # increasing on [0, L], so it ranges from 0 to 1 there
    xs = np.linspace(0.0, L, 2001)
    assert np.all(np.diff(p(xs)) > 0)


@pytest.mark.parametrize(
    ("row", "L"),
    [
        ((1.3876, 0.7395, 0.1893, 0.0223), 180.0),  # Table III.7, R G B
        ((1.08637, 2.84293, 0.04980, 0.0503), 180.0),  # Table V.1, R G B
    ],
)
def test_thesis_rgb_rows_do_not_satisfy_s0_equal_0(row, L):
    C, P, Z, Omega = row
    s0 = float(_s(0.0, C, P, Z, Omega, L))
    assert s0 == pytest.approx(-0.05, abs=0.002)  # the claim: S(0) ~ -0.05, not 0
    exact = solve_sigmoid(30.0, 150.0, 180.0)
    assert float(exact(0.0)) == pytest.approx(0.0, abs=1e-12)
    # so the exact solution is a different curve
    assert abs(exact.C - C) > 0.05 or abs(exact.P - P) > 0.05


def test_exact_rgb_solution_is_symmetric():
    # 30 and 150 lie symmetrically about L/2 = 90, so the logistic is centred: P = 1
    p = solve_sigmoid(30.0, 150.0, 180.0)
    assert p.P == pytest.approx(1.0, abs=1e-9)
    assert (round(p.C, 5), round(p.Z, 5), round(p.Omega, 6)) == (1.19001, 0.07984, 0.027162)


def test_table_iii6_is_the_solution_for_noise_20_not_10():
    C, P, Z, Omega, L = 1.2668, 0.4412, 0.1718, 0.0239, 200.0
    published = _s([0.0, 10.0, 150.0, 200.0], C, P, Z, Omega, L)
    # the published row meets S(0)=0, S(150)=0.9, S(200)=1 but not S(10)=0.1 ...
    np.testing.assert_allclose(published[[0, 2, 3]], [0.0, 0.9, 1.0], atol=3e-4)
    assert published[1] == pytest.approx(0.047, abs=0.001)
    # ... it is the exact solution for a noise level of 20
    p20 = solve_sigmoid(20.0, 150.0, 200.0)
    assert (round(p20.C, 4), round(p20.P, 4), round(p20.Z, 4), round(p20.Omega, 4)) == (
        C,
        P,
        Z,
        Omega,
    )
    p10 = solve_sigmoid(10.0, 150.0, 200.0)
    assert abs(p10.C - C) > 1.0


def test_config_defaults_solve():
    cfg = SegmentationConfig()
    for name in cfg.channels:
        lv = cfg.sigmoid[name]
        p = solve_sigmoid(lv.noise, lv.saturation, lv.range_L)
        assert isinstance(p, SigmoidParams)
        np.testing.assert_allclose(p.residuals(lv.noise, lv.saturation), 0.0, atol=1e-9)


@pytest.mark.parametrize(
    "levels",
    [
        (0.0, 1.0, 2.0),
        (-1.0, 1.0, 2.0),
        (2.0, 1.0, 3.0),
        (1.0, 3.0, 3.0),
        (float("nan"), 1.0, 2.0),
        (1.0, float("inf"), 2.0),
        ("a", 1.0, 2.0),
        (None, 1.0, 2.0),
    ],
)
def test_bad_levels_raise(levels):
    with pytest.raises(InputError):
        solve_sigmoid(*levels)


@pytest.mark.parametrize("levels", [(0.5, 0.6, 100.0), (0.01, 0.99, 1.0)])
def test_unsolvable_levels_raise(levels):
    # a steep step far below L/2 overflows P; noise and saturation near both ends would need
    # an inverted S, which eq. 3.19 cannot take
    with pytest.raises(InputError, match="sigmoid levels"):
        solve_sigmoid(*levels)


@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(1e-3, 0.98),
    b=st.floats(1e-3, 0.98),
    L=st.floats(1e-3, 1e4),
)
def test_any_ordered_levels_solve_exactly_or_raise(a, b, L):
    noise, sat = sorted((a * L, b * L))
    if not noise < sat:
        return
    try:
        p = solve_sigmoid(noise, sat, L)
    except InputError:
        return  # no sigmoid of eq. 3.19 meets them (the message says so)
    got = _s([0.0, noise, sat, L], p.C, p.P, p.Z, p.Omega, p.L)
    np.testing.assert_allclose(got, [0.0, 0.1, 0.9, 1.0], atol=1e-9)
    assert p.Omega > 0
