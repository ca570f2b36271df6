"""The fixed-bed reference solver (granjax.validation.link_bounce_back): TRT (Lambda = 3/16)
with link-wise interpolated bounce-back on the exact spheres, the central linear
interpolation (CLI) by default.

- Simple cubic arrays of spheres against Zick & Homsy (1982, Table 2: K = F / (6 pi mu a U)
  = 4.292 at solid fraction 0.125 and 15.4 at 0.343), with F = G L^3 (the body force rho g
  on the fluid is the mean pressure gradient G of their problem; the sphere's share G V_s is
  that gradient's buoyancy) and U the superficial velocity, L = 16 cells. Measured (CLI):
  K / K_ZH = 1.0035 and 1.0034 at 0.343 (d = 13.9 cells, tau 0.6 and 1.0), 0.9989 and
  0.9991 at 0.125 (d = 9.9); Bouzidi's linear scheme at 0.343: 0.9948 and 0.9637, its
  permeability moving with tau (1.0019 at 0.5245).
- slow: the poured 3D packing's bulk window (experiments/packing_permeability_links.py) at
  6 cells per d against Kozeny-Carman within 20 % (issue 20's must-show, which the
  coupling's partially saturated cells miss by 1.2-5x at that resolution:
  experiments/psm_guo_shift.md).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from granjax.validation.array_drag import ZICK_HOMSY_SC_TABLE
from granjax.validation.link_bounce_back import permeability, sphere_links

jax.config.update("jax_enable_x64", True)


def _array_drag_ratio(fraction: float, tau: float, scheme: str = "cli") -> float:
    """K / K_ZH of the simple cubic array at `fraction`, L = 16 cells."""
    side = 16
    d = (6 * fraction / math.pi) ** (1 / 3) * side
    # off the node grid, so the cut links' q take every value
    centre = np.array([[side / 2 - 0.33, side / 2 - 0.39, side / 2 - 0.43]])
    geo = sphere_links(centre, np.array([d / 2]), (side,) * 3, scheme=scheme)
    assert geo.cut.any() and geo.q[geo.cut].min() > 0.0 and geo.q[geo.cut].max() <= 1.0
    force = 1e-6
    res = permeability(geo, tau, force=force, steady=1e-6, max_steps=6000)
    nu = (tau - 0.5) / 3.0
    k_drag = force * side**3 / (6 * math.pi * nu * (d / 2) * res.superficial)
    return k_drag / ZICK_HOMSY_SC_TABLE[fraction]


@pytest.mark.parametrize("scheme,tau", [("cli", 1.0), ("bouzidi", 0.8671)])
def test_dense_cubic_array_drag_matches_zick_homsy(scheme, tau):
    """Solid fraction 0.343 within 2 % (CLI at tau 1.0, measured +0.34 %) and 5 % (Bouzidi at
    the packing runs' tau 0.8671, measured -2.66 %) of Zick & Homsy."""
    ratio = _array_drag_ratio(0.343, tau, scheme)
    print(f"{scheme} tau {tau}: K / K_ZH {ratio:.4f}")
    assert abs(ratio - 1.0) < (0.02 if scheme == "cli" else 0.05), ratio


@pytest.mark.slow
def test_cubic_array_drag_does_not_depend_on_tau_with_cli():
    """Solid fraction 0.343, CLI at tau 0.6 against 1.0: within 0.1 % of each other
    (measured 0.01 %) and 2 % of Zick & Homsy; Bouzidi's scheme moves by 3 % between the
    same two (0.9948 -> 0.9637): asserted above 1 %, the reason its packing results carry
    their tau."""
    low, high = _array_drag_ratio(0.343, 0.6), _array_drag_ratio(0.343, 1.0)
    assert abs(low - 1.0) < 0.02 and abs(low - high) < 1e-3, (low, high)
    b_low, b_high = (_array_drag_ratio(0.343, t, "bouzidi") for t in (0.6, 1.0))
    assert b_low - b_high > 0.01, (b_low, b_high)


@pytest.mark.slow
def test_dilute_cubic_array_drag_matches_zick_homsy():
    """Solid fraction 0.125, CLI at tau 1.0: within 1 % (measured -0.09 %)."""
    ratio = _array_drag_ratio(0.125, 1.0)
    assert abs(ratio - 1.0) < 0.01, ratio


@pytest.mark.slow
def test_packing_permeability_at_six_cells_per_d_within_20_percent_of_kozeny_carman():
    """Bouzidi at the most viscous scene's tau for 6 cells per d (0.8671), seed 0's window
    (60 x 36 x 54 nodes, porosity 0.412): measured k / k_KC = 0.899 (3,800 steps, 232 s).
    The same window gives 1.233 at 4 cells per d and 0.635 at tau 0.5245 (the scheme's tau
    dependence in a packing whose throats are 1-2 cells): the packing is as permeable as
    Kozeny-Carman within the method's spread, where the coupling's partially saturated
    cells give 5.21 (experiments/psm_guo_shift.md, section 3)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import packing_permeability_links as links

    row = links.measure(0, 6.0, 0.8671)
    assert abs(row["k_over_kc"] - 1.0) < 0.2, row
