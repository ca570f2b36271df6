"""The dry continuum against packing ensembles of the 2D DEM, with the grid converged and the
front measured as the DEM measures it (issue 21's dry check, redone).

Why this script exists: experiments/continuum_dry_vs_dem.py compares the continuum at 10
cells across L_i with one DEM packing per a. Three things in that comparison are not what
they seem, and this script measures each:

1. **The continuum's runout is not converged at 10 cells.** It is the front edge of the
   farthest material point, and a film thinner than a grain creeps ahead of the deposit as
   the grid is refined (a = 0.99: 1.16, 1.48, 1.68 at 10, 20, 30 cells). A DEM deposit has
   no layer thinner than one grain: its front is the continuous deposit (grains linked by
   gaps below d/2, `granjax.observables`). The continuum's comparable front is where the
   deposit is at least d/2 thick (`CollapseObservables.deposit_front`); it converges by 20
   cells.
2. **One packing per a is an anecdote.** Each DEM case here is three seeded pours; the
   tables give the mean and the sample standard deviation.
3. **a = 0.46 at L_i = 4 cm is a column under four grains tall.** The same a is run at
   L_i = 8 and 12 cm (L_i / d = 16 and 24.5, H_i = 8 and 12 grains): the DEM runout depends
   on L_i / d there, which is the finite-size effect of Man, Huppert & Galindo-Torres 2021
   (GRL, arXiv:2012.03287, "the column radius/grain size ratio has a strong influence on the
   collapse behavior") and of Warnett et al. 2014 (Granular Matter 16, 115: the final
   radius depends on the ratio of column radius to grain diameter).

It also measures the DEM's **effective basal friction** during the flow (sum of the floor's
tangential contact forces resisting motion over the sum of its normal forces, for grains
moving faster than 1 cm/s, every frame), against the continuum's Coulomb floor, which is
set to the contact friction 0.34: rolling discs (rolling resistance 0.1) do not shear the
floor at their contact friction.

DEM: the discs of experiments/dry_aspect_ratio.py (mu_p = 0.34, mu_r = 0.1, e = 0.6, wall
friction 0.34), 10 tau_c, 60 frames, seeds 0, 1, 2. Continuum: the law fitted to the
collapse DEM's own coarse-grained fields (experiments/continuum_closure_fields.json, "dry"),
solid fraction 0.8, each column alone on its own grid, 0.8 s, cells across L_i in CELLS,
floor friction 0.34 and the DEM's measured basal friction.

    nice -n 10 .venv/bin/python experiments/continuum_dem_ensemble.py          # ~25 min
    nice -n 10 .venv/bin/python experiments/continuum_dem_ensemble.py --reuse-dem

Writes experiments/continuum_dem_ensemble_dem.csv (one row per DEM run),
experiments/continuum_dem_ensemble.csv (one row per continuum run) and prints the tables of
experiments/continuum_dem_ensemble.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import h5py
import jax
import numpy as np
from _common import HERE, OUT, table
from dry_aspect_ratio import scene_document

from granjax.continuum import (
    Column,
    ContinuumParams,
    Fluid,
    Material,
    TransientLaw,
    collapse_setup,
    make_forward,
)
from granjax.continuum.fit import batched, make_case_batch
from granjax.models import collapse
from granjax.observables import deposit_front
from granjax.output import io
from granjax.run import simulate

GRAIN = 4.9e-3                     # d [m], the paper's beads
CASES = ((0.04, 0.5), (0.04, 1.0), (0.04, 1.73), (0.04, 3.0), (0.08, 0.5), (0.12, 0.5),
         (0.12, 1.0), (0.12, 1.73), (0.12, 3.0))
SEEDS = (0, 1, 2)
CELLS = (10, 20, 30)
ROLLING = 0.1
DEM_CSV = HERE / "continuum_dem_ensemble_dem.csv"
CONTINUUM_CSV = HERE / "continuum_dem_ensemble.csv"


def tank_length(length: float, a: float) -> float:
    """[m]: room for the longest runout measured here ((L_f - L_i)/L_i = 4.2 at a = 1.73
    and L_i / d = 24.5, so about 2.5 a) with a margin; the DEM's tank has been 1 m, which
    the a = 3 column at L_i = 12 cm would reach (L_f ~ 1 m)."""
    return max(0.3, 6 * length, length * (2 + 3.5 * a))


def basal_friction(path: Path, moving_speed: float = 0.01) -> tuple[float, float]:
    """(resisting, magnitude): the floor's tangential force opposing each moving grain's
    motion, and its magnitude, summed over all frames and divided by the summed normal
    force, for floor contacts of grains faster than `moving_speed` [m/s]."""
    resist = magnitude = normal = 0.0
    with h5py.File(path) as fh:
        frames = fh["frames"]
        for k in range(fh["time"].shape[0]):
            i, j = frames["contact_i"][k], frames["contact_j"][k]
            valid = frames["contact_valid"][k].astype(bool)
            force, branch = frames["contact_force"][k], frames["contact_branch"][k]
            velocity = frames["velocity"][k]
            # walls are j < 0; the floor's branch points straight down from the grain
            floor = valid & (j < 0) & (branch[:, 1] < 0) & (
                np.abs(branch[:, 0]) < 0.2 * np.abs(branch[:, 1]))
            sel = floor & (np.linalg.norm(velocity[i], axis=1) > moving_speed)
            direction = np.sign(velocity[i[sel], 0])
            resist += float(-(force[sel, 0] * direction).sum())
            magnitude += float(np.abs(force[sel, 0]).sum())
            normal += float(force[sel, 1].sum())
    return resist / normal, magnitude / normal


def run_dem(out_dir: Path, rows: list[dict] | None = None) -> list[dict]:
    """The DEM ensembles of CASES not yet in `rows` (all without), appended to them."""
    rows = list(rows or [])
    done = {(r["length_cm"], r["a_target"], r["seed"]) for r in rows}
    for length, a in CASES:
        for seed in SEEDS:
            if (100 * length, a, seed) in done:
                continue
            doc = scene_document(a, ROLLING, 10.0, out_dir, False, length=length, seed=seed,
                                 frames=60, tank_length=max(1.0, tank_length(length, a)))
            sim, _ = collapse.build(doc)
            t0 = time.perf_counter()
            path = simulate.run(sim, out_dir, progress=False, make_plots=False)
            with io.open_results(path) as fh:
                speed = np.linalg.norm(fh["frames/velocity"][-1], axis=-1)
                row = {"length_cm": 100 * length, "a_target": a, "seed": seed,
                       "a": float(fh.attrs["aspect_ratio"]),
                       "grains": int(fh["radius"].shape[0]),
                       "runout": float(fh["normalised_runout"][()]),
                       "height": float(fh["normalised_height"][()]),
                       "moving_fraction": float(np.mean(speed > 0.01))}
            row["basal_friction"], row["basal_friction_magnitude"] = basal_friction(path)
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
            print(f"DEM L_i = {100 * length:g} cm a = {row['a']:.2f} seed {seed}: "
                  f"runout {row['runout']:.3f} H_f {row['height']:.3f} basal "
                  f"{row['basal_friction']:.3f} ({row['wall_s']:.0f} s)", flush=True)
    io.write_csv(DEM_CSV, rows)
    return rows


def read_dem() -> list[dict]:
    with open(DEM_CSV) as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def ensembles(dem: list[dict]) -> list[dict]:
    """Mean and sample standard deviation of each (L_i, a) case over its seeds."""
    out = []
    for length, a in CASES:
        sel = [r for r in dem if r["length_cm"] == 100 * length and r["a_target"] == a]
        stats = {"length": length, "a_target": a, "members": len(sel)}
        for key in ("a", "runout", "height", "basal_friction", "basal_friction_magnitude"):
            values = np.array([r[key] for r in sel])
            stats[key] = float(values.mean())
            stats[key + "_sd"] = float(values.std(ddof=1))
        out.append(stats)
    return out


def fields_law() -> TransientLaw:
    mu_c, mu_f, g_0 = json.loads((HERE / "continuum_closure_fields.json").read_text()
                                 )["dry"]["constants"]
    return TransientLaw(mu_c, mu_f, g_0)


def run_continuum(case: dict, cells: int, floor_friction: float) -> dict:
    length, a = case["length"], case["a"]
    material = Material(solid_fraction=0.8, floor_friction=floor_friction)
    tank = tank_length(length, a)
    setup = collapse_setup(max_length=length, max_height=a * length, tank_length=tank,
                           duration=0.8, cells_across=cells, frames=20, material=material,
                           profile_points=int(round(tank / 2.5e-4)))
    params = make_case_batch(ContinuumParams(law=fields_law(), material=material),
                             [Column(length, a * length)], [Fluid()])
    t0 = time.perf_counter()
    obs = jax.block_until_ready(jax.jit(batched(make_forward(setup)))(params)).observables
    grid, profile = np.asarray(setup.profile_grid), np.asarray(obs.profile[0])
    front = np.asarray(obs.front[0])
    return {"length_cm": 100 * length, "a": a, "cells": cells,
            "floor_friction": floor_friction,
            "runout_point": (float(obs.runout[0]) - length) / length,
            "runout_half_grain": (float(obs.deposit_front[0]) - length) / length,
            "runout_one_grain": (float(deposit_front(grid, profile, GRAIN)) - length) / length,
            "height": float(obs.final_height[0]) / length,
            "front_change_last_frame_mm": 1e3 * float(front[-1] - front[-2]),
            "wall_s": time.perf_counter() - t0}


def report(cases: list[dict], rows: list[dict]) -> None:
    print(*table(
        ["L_i [cm]", "L_i / d", "a", "DEM runout", "DEM H_f / L_i", "DEM basal friction",
         "(magnitude)"],
        [(c["length"] * 100, c["length"] / GRAIN, f"{c['a']:.2f}",
          f"{c['runout']:.2f} +- {c['runout_sd']:.2f}",
          f"{c['height']:.2f} +- {c['height_sd']:.2f}",
          f"{c['basal_friction']:.3f} +- {c['basal_friction_sd']:.3f}",
          f"{c['basal_friction_magnitude']:.3f}") for c in cases],
        ["{:g}", "{:.1f}", "{}", "{}", "{}", "{}", "{}"]), sep="\n")
    by_case = {(c["length"] * 100, round(c["a"], 6)): c for c in cases}
    lines = []
    for r in rows:
        c = by_case[(r["length_cm"], round(r["a"], 6))]
        lines.append((r["length_cm"], f"{r['a']:.2f}", r["cells"], r["floor_friction"],
                      r["runout_point"], r["runout_half_grain"],
                      100 * (r["runout_half_grain"] / c["runout"] - 1),
                      100 * c["runout_sd"] / c["runout"], r["height"],
                      100 * (r["height"] / c["height"] - 1)))
    print(*table(
        ["L_i [cm]", "a", "cells", "floor", "runout (farthest point)",
         "runout (h >= d/2)", "vs DEM mean", "DEM sd", "H_f / L_i", "vs DEM mean"],
        lines, ["{:g}", "{}", "{}", "{:.3g}", "{:.2f}", "{:.2f}", "{:+.0f} %", "{:.0f} %",
                "{:.2f}", "{:+.0f} %"]), sep="\n")


FLOORS = ("contact", "resisting", "magnitude")


def floor_frictions(cases: list[dict]) -> dict[str, float]:
    """The continuum's floor friction choices: the contact friction 0.34, and the DEM's
    measured basal friction (ensemble mean over all cases), signed (the mean basal shear
    stress over the normal stress) and in magnitude."""
    return {"contact": 0.34,
            "resisting": round(float(np.mean([c["basal_friction"] for c in cases])), 3),
            "magnitude": round(float(np.mean([c["basal_friction_magnitude"]
                                              for c in cases])), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reuse-dem", action="store_true",
                        help=f"read the DEM ensembles from {DEM_CSV.name}; run only the "
                             "cases it lacks")
    parser.add_argument("--cells", type=int, nargs="+", default=list(CELLS))
    parser.add_argument("--floors", nargs="+", choices=FLOORS, default=list(FLOORS),
                        help="floor frictions to run; the CSV's rows of the others are kept")
    args = parser.parse_args()
    dem = run_dem(OUT / "continuum_dem_ensemble", read_dem() if args.reuse_dem else None)
    cases = ensembles(dem)
    floors = floor_frictions(cases)
    chosen = {floors[name] for name in args.floors}
    rows = []
    if set(args.floors) != set(FLOORS) and CONTINUUM_CSV.is_file():
        with open(CONTINUUM_CSV) as fh:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)
                    if float(r["floor_friction"]) not in chosen]
    for case in cases:
        for name in args.floors:
            floor = floors[name]
            # the grid study at the contact friction; the converged grids for the others
            for cells in args.cells if name == "contact" else args.cells[-2:]:
                rows.append(run_continuum(case, cells, floor))
                r = rows[-1]
                print(f"continuum L_i = {r['length_cm']:g} cm a = {r['a']:.2f} floor {floor} "
                      f"{cells} cells: point {r['runout_point']:.3f} d/2 "
                      f"{r['runout_half_grain']:.3f} H_f {r['height']:.3f} "
                      f"({r['wall_s']:.0f} s)", flush=True)
    rows.sort(key=lambda r: (r["length_cm"], r["a"], -r["floor_friction"], r["cells"]))
    io.write_csv(CONTINUUM_CSV, rows)
    report(cases, rows)


if __name__ == "__main__":
    main()
