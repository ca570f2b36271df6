"""The poured 3D packing's own permeability, by link-wise interpolated bounce-back on the
exact spheres (issue 20): is the packing as permeable as Kozeny-Carman says, apart from the
coupling's partially saturated cells?

The same bulk window of the shipped pours as `paper_3d_permeability.py` (10 x 6 x 9 d, 1-2 d
from every wall, made periodic, every grain that cuts it at its true position), grains held,
a body force along x, TRT (Lambda = 3/16) with Bouzidi's linear interpolated bounce-back on
each link that crosses a sphere (`granjax.validation.link_bounce_back`), to a steady flux;
Darcy k = nu U / g against Carman's 180 and Ergun's 150 at the window's porosity (sub-grid).
The method's own check: the simple cubic array against Zick & Homsy (1982), in
tests/test_link_bounce_back.py.

    nice .venv/bin/python experiments/packing_permeability_links.py [--cells 4 6 8]
        [--taus 0.8671 0.5245] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import csv
import os
import time

from _common import HERE

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import paper_3d_permeability as perm  # noqa: E402

from granjax.validation.link_bounce_back import permeability, sphere_links  # noqa: E402

CSV = HERE / "packing_permeability_links.csv"


def measure(seed: int, cells_per_d: float, tau: float) -> dict:
    """One row: the window of pour `seed` at `cells_per_d`, TRT at `tau`."""
    centres, radii, _ = perm.packing(seed)
    c, r, box, porosity, centred = perm.window(centres, radii, cells_per_d)
    t0 = time.time()
    geo = sphere_links(c, r, box, scheme="bouzidi")
    res = permeability(geo, tau, force=1e-7, chunk=200, steady=1e-5)
    d_cells = 2.0 * float(radii.mean()) / (2.0 * float(radii.mean()) / cells_per_d)
    k_d2 = res.k / d_cells**2
    return {"seed": seed, "cells_per_d": cells_per_d, "tau": tau, "box": "x".join(map(str, box)),
            "grains_centred": centred, "porosity": round(porosity, 4),
            "porosity_nodes": round(res.porosity_nodes, 4), "k_over_d2": k_d2,
            "k_over_kc": k_d2 / perm.kozeny_carman(porosity),
            "k_over_ergun": k_d2 / perm.ergun(porosity), "steps": res.steps,
            "wall_s": round(time.time() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=float, nargs="+", default=[4.0, 6.0])
    parser.add_argument("--taus", type=float, nargs="+", default=[0.8671, 0.5245])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    args = parser.parse_args(argv)
    rows = []
    for seed in args.seeds:
        for cpd in args.cells:
            for tau in args.taus:
                row = measure(seed, cpd, tau)
                rows.append(row)
                print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                for k, v in row.items()), flush=True)
    with CSV.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {CSV}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
