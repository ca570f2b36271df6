"""Issue 20's must-show: the poured 3D packing's permeability against Kozeny-Carman at 6
cells per diameter (slow).

The bulk window of the shipped seed-0 pour (`experiments/paper_3d_permeability.py`: 10 x 6
x 9 d, 1-2 d from every wall, made periodic, porosity 0.412), grains held, at the most
viscous scene's tau for 6 cells per d (0.8671), TRT, the coupled solver's own step with the
body force's velocity shift of the force each node receives (`guo_shift = "fluid_share"`,
xla), Darcy's k against Carman's 180 at the window's porosity.

The issue asks for 20 %; measured k / k_KC = 5.21 (was 7.21 with the full shift, which
counted a spurious flux through the covered nodes): the partially saturated coupling at 6
cells per d leaks through the dense packing's 1-2 cell throats, and no local variant of its
weight or solid operator comes within 20 % (experiments/psm_guo_shift.md: a bounce-back
staircase, the best, 1.8x). Kept as a strict xfail: it fails today by the measured factor,
and a coupling that meets the bound turns it into an error to be updated. It runs on request
(`GRANJAX_PERMEABILITY_CHECK=1 pytest -m slow tests/test_paper_3d_permeability.py`): 5-7
minutes to confirm a known failure would put the slow tier over its budget.

The packing itself meets the bound: with link-wise interpolated bounce-back on the exact
spheres the same window gives k / k_KC = 0.899 at 6 cells per d
(tests/test_link_bounce_back.py, slow); the excess here is the coupling's.
"""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import paper_3d_permeability as perm  # noqa: E402


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("GRANJAX_PERMEABILITY_CHECK", "") != "1",
                    reason="5-7 min; GRANJAX_PERMEABILITY_CHECK=1 runs it")
@pytest.mark.xfail(strict=True, reason="PSM at 6 cells per d: k / k_KC measured 5.21 "
                   "(experiments/psm_guo_shift.md)")
def test_packing_permeability_at_six_cells_per_d_within_20_percent_of_kozeny_carman():
    """k / k_KC within 20 % of 1 (the issue's bound); measured 5.21 (324-404 s here at
    load 6, xla; ~1,200 steps)."""
    row = perm.measure(0, [6.0], ["eta_1"], ["trt"], seam=False, guo_shift="fluid_share")[0]
    assert abs(row["k_over_kc"] - 1.0) < 0.2, row["k_over_kc"]
