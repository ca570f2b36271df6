"""The seed paper's experiment in 3D (issue 20): packings, the dry ensemble, the coupling's 3D
checks, the immersed cost, and one results page.

Stages (each writes a CSV in experiments/ and is skipped when `--only` names others):

- `pour`: the paper's column (L_i = 6 cm, H_i = 10.3 cm, 13.3 d deep) poured in 3D for
  seeds 0, 1, 2 through `configs/paper_3d_dry.toml`'s own packing spec, cached in
  configs/packings (shipped, so another machine starts from the same grains).
- `dry`: `configs/paper_3d_dry.toml` to rest for each packing: runout, H_f, the front x_f(t)
  and the deposit h(x), mean and spread over the ensemble; the 2D scene
  (`configs/dry_collapse.toml`, mu_r = 0.1) over the same seeds beside it.
- `settling`: one sphere settling in a closed box, the ten Cate et al. (2002) experiment
  (experiments/data/ten_cate2002_settling.csv), peak velocity against the measured one.
- `permeability`: a bulk window of the poured 3D column made periodic, grains held still,
  Darcy's permeability against Kozeny-Carman and Ergun at the window's own porosity, against
  cells per diameter, the viscous scenes' tau and the collision model
  (experiments/paper_3d_permeability.py).
- `cost`: the immersed 3D scene on a reduced tank, a few frames at 4 and 6 cells per
  diameter: lattice size, steps, wall time per simulated second, resident memory; the
  paper-scale projection from the measured node-update rate.
- `regimes`: the most viscous case (0.1 Pa s) over its flowing phase, 3D (reduced tank) and
  2D, every packing: the RVEs' ST = I / I_v against the paper's viscous regime (ST <= 1),
  their contact pressure against the threshold that ST = 1 sets, the grains' Stokes number
  at their measured speeds, the pore pressure under the column (issue 20 item 5).
- `report`: experiments/paper_3d.md from the CSVs.

    nice .venv/bin/python experiments/paper_3d.py [--only pour dry ...] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
from pathlib import Path

# (importing _common also selects matplotlib's file-only Agg backend)
from _common import CONFIGS, DATA, HERE, ROOT, load_config, table  # noqa: E402

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import paper_3d_permeability as bulk_permeability  # noqa: E402  (experiments/)

from granjax import observables as obs  # noqa: E402
from granjax.config import Document  # noqa: E402
from granjax.dem.packing import load_or_deposit  # noqa: E402
from granjax.models import build_model  # noqa: E402
from granjax.models.collapse import (  # noqa: E402
    deposit_observables,
    packing_spec,
    read_collapse_config,
)
from granjax.models.settling import step_velocities  # noqa: E402
from granjax.output import io  # noqa: E402
from granjax.rheology import ST_INERTIAL_MIN, ST_VISCOUS_MAX  # noqa: E402
from granjax.run import simulate  # noqa: E402
from granjax.run.sweep import toml_text  # noqa: E402

EXPERIMENTS = HERE
FIGURES = ROOT / "docs" / "figures"
OUT = ROOT / "out" / "paper_3d"
TEN_CATE = DATA / "ten_cate2002_settling.csv"
SEEDS = (0, 1, 2)
THICK = 1.5               # [d]: the deposit front thicker than a monolayer


def write_rows(path: Path, rows: list[dict]) -> None:
    io.write_csv(path, rows)
    print(f"wrote {path.relative_to(ROOT)} ({len(rows)} rows)", flush=True)


# The text columns of this study's CSVs (every other column is a number).
TEXT_COLUMNS = ("name", "file", "case", "tag", "collision", "box", "fluid", "backend", "grid",
                "coupling", "note", "window", "guo_shift")


def public(rows: list[dict]) -> list[dict]:
    """The rows without their "_"-prefixed entries (arrays kept for the figures)."""
    return [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]


def read_rows(path: Path) -> list[dict]:
    """A CSV's rows (`io.read_csv`: '#' comment lines skipped), [] if it is not written yet."""
    return io.read_csv(path, text=TEXT_COLUMNS) if path.exists() else []


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# -- pour -----------------------------------------------------------------------------------

def pour(seeds) -> list[dict]:
    rows = []
    data = load_config("paper_3d_dry")
    data["column"]["packing_cache"] = str(CONFIGS / "packings")
    for seed in seeds:
        data["column"]["packing_seed"] = seed
        cfg, params = read_collapse_config(Document(data, "paper_3d_dry"))
        spec = packing_spec(cfg, params)
        t0 = time.perf_counter()
        packing = load_or_deposit(spec, cfg.packing_cache)
        rows.append({"seed": seed, "grains": packing.count, "height_cm": 100 * packing.height,
                     "solid_fraction": packing.solid_fraction,
                     "pour_steps": packing.steps, "pour_wall_s": packing.wall_time,
                     "file": spec.filename(), "load_s": time.perf_counter() - t0})
        print(rows[-1], flush=True)
    write_rows(EXPERIMENTS / "paper_3d_packings.csv", rows)
    return rows


# -- dry ensemble ---------------------------------------------------------------------------

def collapse_run(data: dict, name: str, out_dir: Path) -> dict:
    """Run one collapse document; the deposit and front from its results file."""
    data["scene"]["name"] = name
    data["run"]["out_dir"] = str(out_dir)
    path = out_dir / f"{name}.h5"
    sim, settings = build_model(Document(data, name))
    if path.exists():               # an earlier run of this stage: read it, do not rerun
        with io.open_results(path) as fh:
            wall = float(fh.attrs.get("wall_time_s", math.nan))
    else:
        t0 = time.perf_counter()
        # the config beside the results: `granjax analyse` reads the fluid from it (a run
        # stored without it reads as dry)
        path = simulate.run(sim, out_dir, config_text=toml_text(data), progress=False,
                            make_plots=name.endswith("seed0"),
                            checkpoint_every=settings.checkpoint_every, resume=True)
        wall = time.perf_counter() - t0
    with io.open_results(path) as fh:
        position = fh["frames/position"][()]
        radius = fh["radius"][()]
        t = fh["time"][()]
        speed = np.linalg.norm(fh["frames/velocity"][-1], axis=-1)
        a = float(fh.attrs["aspect_ratio"])
    # the deposit's observables from the last frame, with this granjax's observables
    # (results written before d2674d8 measured the 3D heights across the depth)
    cfg, _ = read_collapse_config(Document(data, name))
    deposit = {k: np.asarray(v) for k, v in
               deposit_observables(cfg, position[-1], radius).items()}
    row = {"name": name, "grains": int(radius.shape[0]), "a": a,
           "runout": float(deposit["normalised_runout"]),
           "height": float(deposit["normalised_height"]),
           "L_f_cm": 100 * float(deposit["runout"]),
           "H_f_cm": 100 * float(deposit["final_height"]),
           "t_end_s": float(t[-1]), "moving_fraction": float(np.mean(speed > 0.01)),
           "steps": sim.n_steps, "wall_s": wall, "peak_rss_mib": peak_rss_mib()}
    profile, grid = deposit["height_profile"], deposit["profile_x"]
    # A 3D deposit on a smooth floor ends in a monolayer of rolling spheres; the connected
    # runout follows it. The front of the deposit thicker than THICK grain diameters is
    # reported beside it: the first profile point beyond the column where h(x) falls below
    # that (rolling spheres stack up again against the end wall).
    d = 2.0 * float(np.mean(radius))
    below = np.nonzero((profile < THICK * d) & (grid > float(data["column"]["length"])))[0]
    row["L_thick_cm"] = 100 * float(grid[below[0]]) if below.size else math.nan
    row["runout_thick"] = (row["L_thick_cm"] / 100 - float(data["column"]["length"])) \
        / float(data["column"]["length"])
    width = float(data["observables"]["width"]) if "observables" in data else 2.45e-4
    front = np.asarray(obs.front_history(position, radius, width=width))
    return row | {"_time": t, "_front": front, "_grid": grid, "_profile": profile}


def dry(seeds) -> list[dict]:
    runs = []
    for dim, config in ((3, "paper_3d_dry"), (2, "dry_collapse")):
        for seed in seeds:
            data = load_config(config)
            data["column"]["packing_seed"] = seed
            if dim == 3:
                data["column"]["packing_cache"] = str(CONFIGS / "packings")
            else:
                data["column"]["packing_cache"] = str(ROOT / "out" / "packings")
                data["run"]["duration"] = 1.0
            row = collapse_run(data, f"dry_{dim}d_seed{seed}", OUT / f"dry_{dim}d")
            row["dimension"], row["seed"] = dim, seed
            runs.append(row)
            print(f"{dim}D seed {seed}: (L_f - L_i)/L_i = {row['runout']:.3f}, H_f/L_i = "
                  f"{row['height']:.3f}, {row['grains']} grains, {row['wall_s']:.0f} s, "
                  f"moving {100 * row['moving_fraction']:.1f} %", flush=True)
    write_rows(EXPERIMENTS / "paper_3d_dry.csv", public(runs))
    plot_dry(runs)
    return runs


def plot_dry(runs: list[dict]) -> None:
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    colours = {3: "tab:blue", 2: "tab:orange"}
    for dim in (3, 2):
        sel = [r for r in runs if r["dimension"] == dim]
        if not sel:
            continue
        label = (f"3D, {sel[0]['grains']} spheres, walls 13.3 d apart" if dim == 3
                 else f"2D, {sel[0]['grains']} discs, mu_r = 0.1")
        for k, r in enumerate(sel):
            ax0.plot(r["_time"], 100 * r["_front"], color=colours[dim], alpha=0.8, lw=1.2,
                     label=label if k == 0 else None)
            ax1.plot(100 * r["_grid"], 100 * r["_profile"], color=colours[dim], alpha=0.8,
                     lw=1.2, label=label if k == 0 else None)
    ax0.set_xlabel("t [s]")
    ax0.set_ylabel("front x_f [cm]")
    ax0.set_title("dry collapse, A = 1.72: front, one line per packing", fontsize=9)
    ax1.set_xlabel("x [cm]")
    ax1.set_ylabel("deposit h(x) [cm]")
    ax1.set_xlim(0, 30)
    ax1.set_title("final deposit, one line per packing", fontsize=9)
    for ax in (ax0, ax1):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    FIGURES.mkdir(parents=True, exist_ok=True)
    path = FIGURES / "paper_3d_dry.png"
    io.atomic_savefig(fig, path, dpi=140)
    plt.close(fig)
    print(f"wrote {path.relative_to(ROOT)}", flush=True)


# -- settling (ten Cate et al. 2002) --------------------------------------------------------

def settling_document(case: dict, cells_per_diameter: float, tau: float,
                      duration: float) -> Document:
    """One sphere in the closed 100 x 160 x 100 mm box of ten Cate et al. (2002), released
    from rest with its centre 127.5 mm above the floor (bottom 120 mm: h/d = 8)."""
    data = {
        "scene": {"kind": "settling", "name": f"ten_cate_{case['case']}_{cells_per_diameter:g}",
                  "dimension": 3, "dtype": "float32"},
        "box": {"length": 0.100, "height": 0.160, "depth": 0.100, "periodic": False},
        "particles": {"radius": 0.5 * case["diameter_m"],
                      "density": case["particle_density"],
                      "positions": [[0.05, case["release_height_m"], 0.05]]},
        "fluid": {"viscosity": case["viscosity_pa_s"], "density": case["fluid_density"],
                  "cells_per_diameter": cells_per_diameter, "tau": tau, "collision": "trt"},
        "contact": {"normal_stiffness": 2000.0, "restitution": 0.5, "friction": 0.3,
                    "gravity": 9.81},
        "run": {"duration": duration, "frames": 40, "out_dir": str(OUT / "settling")},
    }
    return Document(data, f"ten Cate {case['case']}")


def settling(resolutions=(6, 8), cases=("E1", "E2", "E3", "E4")) -> list[dict]:
    rows = []
    measured = {r["case"]: r for r in read_rows(TEN_CATE)}
    for name in cases:
        case = measured[name]
        for cpd in resolutions:
            # tau: lattice viscosity (tau - 1/2)/3 with the peak lattice speed under ~0.06
            tau = 0.8 if case["reynolds"] < 5 else 0.6
            duration = 1.3 * case["release_height_m"] / case["peak_velocity_m_s"]
            sim, settings = build_model(settling_document(case, cpd, tau, duration))
            t0 = time.perf_counter()
            path = simulate.run(sim, OUT / "settling", progress=False, make_plots=False,
                                checkpoint_every=1000)
            wall = time.perf_counter() - t0
            with io.open_results(path) as fh:
                frames = {k: fh["frames"][k][()] for k in fh["frames"]}
            v = -step_velocities(frames)[:, 0, 1]
            peak = int(np.argmax(v))
            rows.append({"case": name, "reynolds": case["reynolds"], "cells_per_d": cpd,
                         "tau": tau, "steps": len(v), "peak_velocity": float(v[peak]),
                         "peak_time_s": peak * sim.time_step,
                         "measured_peak": case["peak_velocity_m_s"],
                         "error": float(v[peak]) / case["peak_velocity_m_s"] - 1.0,
                         "wall_s": wall})
            print(rows[-1], flush=True)
            np.save(OUT / "settling" / f"velocity_{name}_{cpd}.npy",
                    np.stack([np.arange(len(v)) * sim.time_step, v]))
    write_rows(EXPERIMENTS / "paper_3d_settling.csv", rows)
    return rows


# -- permeability of the poured 3D column ---------------------------------------------------

def permeability(seeds) -> list[dict]:
    """experiments/paper_3d_permeability.py's matrix: a bulk window at 4, 6, 8 cells per d,
    the viscous scenes' own tau, TRT and BGK, the seam check; the other seeds at 4; larger
    hydrodynamic radii at 4."""
    rows = []
    for seed in seeds:
        cells = [4.0, 6.0, 8.0] if seed == seeds[0] else [4.0]
        rows += bulk_permeability.measure(seed, cells, ["eta_1", "eta_0.2"], ["trt", "bgk"],
                                          seam=seed == seeds[0])
        bulk_permeability.write(rows)
    rows += bulk_permeability.measure(seeds[0], [4.0], ["eta_1", "eta_0.2"], ["trt"],
                                      seam=False, ratios=[1.1, 1.2, 1.3])
    bulk_permeability.write(rows)
    return rows


# -- cost of the immersed 3D scene ----------------------------------------------------------

COST_TANK = (0.20, 0.14, 0.065)      # a reduced tank: the paper's column, 20 x 14 cm


COST_CASES = (("water", 4, "xla"), ("water", 4, "native"), ("eta_1", 4, "native"),
              ("water", 6, "xla"), ("water", 6, "native"))


def cost(cases=COST_CASES, steps: int = 10) -> list[dict]:
    """Wall time per lattice step of the paper's immersed scene on a reduced tank (the
    paper's column and depth), warm (compile excluded), median of 3 calls of `steps` steps;
    lattice nodes, DEM substeps, peak resident memory; and the paper-scale projection
    (the full tank's nodes, the run's lattice steps) from the measured rate."""
    from granjax.run.scan import scan_steps

    rows = []
    for fluid, cpd, backend in cases:
        base = load_config(f"paper_3d_{fluid}")
        data = load_config(f"paper_3d_{fluid}")
        data["tank"].update(length=COST_TANK[0], height=COST_TANK[1])
        data["column"]["packing_cache"] = str(CONFIGS / "packings")
        data["fluid"]["cells_per_diameter"] = cpd
        data["fluid"]["backend"] = backend
        data["run"].update(duration=1e-3, frames=1)
        data["scene"]["name"] = f"cost_{fluid}_{cpd}_{backend}"
        t_build = time.perf_counter()
        sim, _ = build_model(Document(data, data["scene"]["name"]))
        run = jax.jit(lambda s, sim=sim: scan_steps(sim.step, sim.params, s, steps))
        state = jax.block_until_ready(run(sim.state))
        t_build = time.perf_counter() - t_build
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            state = jax.block_until_ready(run(state))
            times.append((time.perf_counter() - t0) / steps)
        per_step = float(np.median(times))
        report = sim.attrs["report"]
        grid = report["fluid"].split("grid ")[1].split(",")[0]
        nodes = math.prod(int(n) for n in grid.split("x"))
        dx = 2 * 2.45e-3 / cpd
        full = math.prod(round(length / dx) + 2 for length in (0.38, 0.20, 0.065))
        duration = float(base["run"]["duration"])
        n_steps = math.ceil(duration / sim.time_step)
        rows.append({"fluid": fluid, "cells_per_d": cpd, "backend": backend,
                     "grid": grid, "nodes": nodes, "time_step_s": sim.time_step,
                     "coupling": report["coupling"].split(";")[0],
                     "s_per_step": per_step, "mlups": nodes / per_step / 1e6,
                     "build_compile_s": t_build, "peak_rss_mib": peak_rss_mib(),
                     "full_nodes": full, "full_steps": n_steps,
                     "full_hours": full / nodes * per_step * n_steps / 3600})
        print(rows[-1], flush=True)
    write_rows(EXPERIMENTS / "paper_3d_cost.csv", rows)
    return rows


# -- regimes: does the viscous case have viscous-regime RVEs? -------------------------------

REGIME_FLUID = "eta_1"                  # 0.1 Pa s = 1 g/(cm s), the paper's most viscous case
REGIME_TANK = (0.26, 0.14, 0.065)       # [m]: the column's flowing phase in a reduced tank
REGIME_DURATION = 2.0                   # [s]: the flowing phase, not the creep to rest
REGIME_FRAMES = 40
REGIME_MARGIN = 1.5                     # [d]: RVE centres this far from the front/back walls
MOVING = 0.01                           # [m/s]: a grain "moving" for its Stokes number


def regime_threshold_pressure(viscosity: float, density: float, diameter: float) -> float:
    """[Pa]: the contact pressure below which an RVE's ST = I / I_v = d sqrt(rho_s P) / eta_f
    is at most 1 (the paper's viscous regime). ST holds no shear rate: P alone decides."""
    return (viscosity / diameter) ** 2 / density


def regime_document(dim: int, seed: int) -> dict:
    """The most viscous case over its flowing phase: 3D in the reduced tank, 2D as shipped."""
    if dim == 3:
        data = load_config(f"paper_3d_{REGIME_FLUID}")
        data["tank"].update(length=REGIME_TANK[0], height=REGIME_TANK[1])
        data["column"]["packing_cache"] = str(CONFIGS / "packings")
    else:
        data = load_config(f"immersed_{REGIME_FLUID}")
        data["column"]["packing_cache"] = str(ROOT / "out" / "packings")
    data["column"]["packing_seed"] = seed
    data["run"].update(duration=REGIME_DURATION, frames=REGIME_FRAMES)
    return data


def regime_row(path: Path, dim: int, seed: int, margin: float = REGIME_MARGIN) -> dict:
    """RVE and grain statistics of one run: the paper's ST = I / I_v of the RVEs that pass the
    filter (3D: centres at least `margin` d from the front and back walls), the contact
    pressure against the viscous-regime threshold, the grains' own Stokes number at their
    measured speeds, and the excess pore pressure under the column against the buoyant
    weight it would carry if the grains were fully fluid-supported."""
    from granjax.run import analysis

    info, samples, _ = analysis.analyse_run(path, spacing=0.01)
    if info.viscosity <= 0:
        raise ValueError(f"{path}: no fluid viscosity in its config_toml")
    keep = np.asarray(samples.selected, bool)
    if dim == 3:
        z, depth, d = samples.position[:, 2], info.tank[2], info.diameter
        keep &= (z >= margin * d) & (z <= depth - margin * d)
    st = np.asarray(samples.stokes)[keep]
    pressure = np.asarray(samples.pressure)[keep]
    p_star = regime_threshold_pressure(info.viscosity, info.particle_density, info.diameter)
    with io.open_results(path) as fh:
        speed = np.linalg.norm(fh["frames/velocity"][()], axis=-1)
        t = fh["time"][()]
        basal = analysis.basal_pore_pressure(fh)
        phi = float(fh.attrs["solid_fraction"])      # the poured column's, at rest
    moving = speed[speed > MOVING]
    grain_st = info.particle_density * info.diameter * moving / (18 * info.viscosity)
    # buoyant weight per floor area of the column at rest: (rho_s - rho_f) g phi H_i
    buoyant = (info.particle_density - info.fluid_density) * 9.81 * phi * info.column_height
    flowing = (t > 0.05) & (t < 1.0)
    row = {"dimension": dim, "seed": seed, "rves": int(keep.sum()),
           "st_p05": float(np.percentile(st, 5)), "st_median": float(np.median(st)),
           "st_p95": float(np.percentile(st, 95)), "st_min": float(st.min()),
           "viscous_fraction": float(np.mean(st <= ST_VISCOUS_MAX)),
           "visco_inertial_fraction": float(np.mean((st > ST_VISCOUS_MAX)
                                                    & (st <= ST_INERTIAL_MIN))),
           "inertial_fraction": float(np.mean(st > ST_INERTIAL_MIN)),
           "p_median": float(np.median(pressure)), "p_p05": float(np.percentile(pressure, 5)),
           "p_threshold": p_star, "below_threshold": float(np.mean(pressure <= p_star)),
           "grain_st_median": float(np.median(grain_st)) if grain_st.size else math.nan,
           "grain_st_p95": float(np.percentile(grain_st, 95)) if grain_st.size else math.nan,
           "grain_st_below_1": float(np.mean(grain_st < 1)) if grain_st.size else math.nan,
           "moving_samples": int(moving.size),
           "basal_excess_pa": float(np.max(basal[flowing])) if basal is not None
           and flowing.any() else math.nan,
           "basal_min_pa": float(np.min(basal[flowing])) if basal is not None
           and flowing.any() else math.nan,
           "buoyant_weight_pa": buoyant}
    return row | {"_st": st, "_pressure": pressure, "_t": t, "_basal": basal}


def regimes(seeds) -> list[dict]:
    rows = []
    for dim in (3, 2):
        for seed in seeds:
            data = regime_document(dim, seed)
            run = collapse_run(data, f"regime_{dim}d_seed{seed}", OUT / f"regimes_{dim}d")
            path = OUT / f"regimes_{dim}d" / f"regime_{dim}d_seed{seed}.h5"
            row = regime_row(path, dim, seed)
            row |= {"grains": run["grains"], "wall_s": run["wall_s"],
                    "front_cm": 100 * float(run["_front"][-1]),
                    "tank_cm": 100 * float(data["tank"]["length"])}
            rows.append(row)
            print(f"{dim}D seed {seed}: {row['rves']} RVEs, ST median {row['st_median']:.2f} "
                  f"(5-95 % {row['st_p05']:.2f}-{row['st_p95']:.2f}), ST <= 1: "
                  f"{100 * row['viscous_fraction']:.2f} %, P median {row['p_median']:.1f} Pa "
                  f"(threshold {row['p_threshold']:.2f}), grain St median "
                  f"{row['grain_st_median']:.3f}, basal excess max {row['basal_excess_pa']:.1f}"
                  f" Pa of {row['buoyant_weight_pa']:.0f}, {row['wall_s']:.0f} s", flush=True)
    write_rows(EXPERIMENTS / "paper_3d_regimes.csv", public(rows))
    plot_regimes(rows)
    return rows


def plot_regimes(rows: list[dict]) -> None:
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(15, 4.3), constrained_layout=True)
    colours = {3: "tab:blue", 2: "tab:orange"}
    bins = np.logspace(-1, 3, 61)
    for dim in (3, 2):
        sel = [r for r in rows if r["dimension"] == dim]
        if not sel:
            continue
        name = "3D spheres" if dim == 3 else "2D discs"
        # fractions per bin (log bins: a density would inflate the narrow low bins); values
        # beyond the axes are counted in the end bins
        st = np.concatenate([r["_st"] for r in sel])
        ax0.hist(np.clip(st, bins[0], bins[-1]), bins=bins, histtype="step", lw=1.5,
                 color=colours[dim], weights=np.full(st.size, 100.0 / st.size),
                 label=f"{name}, {st.size} RVE samples")
        p = np.concatenate([r["_pressure"] for r in sel])
        ax1.hist(np.clip(p, 1e-2, 1e3), bins=np.logspace(-2, 3, 61), histtype="step",
                 lw=1.5, color=colours[dim], weights=np.full(p.size, 100.0 / p.size),
                 label=name)
        for k, r in enumerate(sel):
            if r["_basal"] is not None:
                ax2.plot(r["_t"], r["_basal"] / r["buoyant_weight_pa"], color=colours[dim],
                         lw=1.1, alpha=0.8, label=name if k == 0 else None)
    ax0.axvline(ST_VISCOUS_MAX, color="k", ls="--", lw=1)
    ax0.axvline(ST_INERTIAL_MIN, color="k", ls=":", lw=1)
    ax0.set_xscale("log")
    top = ax0.get_ylim()[1]
    ax0.text(0.12, 0.55 * top, "viscous\nST <= 1", fontsize=8)
    ax0.text(12, 0.55 * top, "visco-inertial", fontsize=8)
    ax0.set_xlabel("ST = I / I_v of an RVE (end bins: beyond the axis)")
    ax0.set_ylabel("% of RVE samples per bin")
    ax0.set_title("0.1 Pa s, first 2 s: the RVEs' Stokes ratio", fontsize=9)
    if rows:
        ax1.axvline(rows[0]["p_threshold"], color="k", ls="--", lw=1,
                    label=f"ST = 1: P = {rows[0]['p_threshold']:.2f} Pa")
    ax1.set_xscale("log")
    ax1.set_xlabel("contact pressure P of an RVE [Pa] (end bins: beyond the axis)")
    ax1.set_ylabel("% of RVE samples per bin")
    ax1.set_title("ST = d sqrt(rho_s P) / eta_f: P alone decides", fontsize=9)
    ax2.axhline(1.0, color="k", ls="--", lw=1, label="weight fully fluid-supported")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("basal excess pore pressure / buoyant weight")
    ax2.set_ylim(-0.1, 1.1)
    ax2.set_title("pore pressure under the column (frame-interval means)", fontsize=9)
    for ax in (ax0, ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    FIGURES.mkdir(parents=True, exist_ok=True)
    path = FIGURES / "paper_3d_regimes.png"
    io.atomic_savefig(fig, path, dpi=140)
    plt.close(fig)
    print(f"wrote {path.relative_to(ROOT)}", flush=True)


# -- the results page -----------------------------------------------------------------------

def _spread(values) -> str:
    """'mean +- sd (min-max, n)' of an ensemble."""
    v = np.asarray([x for x in values if isinstance(x, float) and math.isfinite(x)])
    if v.size == 0:
        return "-"
    sd = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
    return f"{v.mean():.3f} +- {sd:.3f} ({v.min():.3f}-{v.max():.3f}, n = {v.size})"


def permeability_table(rows: list[dict], variant: str, value) -> list[str]:
    """The bulk-window permeability rows as a table; `variant` names the column that tells
    the runs apart (`value(row)` its text) besides the collision."""
    return table(
        ["seed", "cells / d", "window", "fluid", "tau", "collision", variant, "grid",
         "porosity", "k / d^2", "Kozeny-Carman", "Ergun", "k / k_KC", "steps", "wall [s]"],
        [(r["seed"], r["cells_per_d"], r["window"], r["fluid"], r["tau"], r["collision"],
          value(r), r["box"], r["porosity"], r["k_over_d2"], r["kozeny_carman"], r["ergun"],
          r["k_over_kc"], r["steps"], r["wall_s"]) for r in rows],
        ["{:.0f}", "{:g}", "{}", "{}", "{:.4f}", "{}", "{}", "{}", "{:.3f}", "{:.3e}",
         "{:.3e}", "{:.3e}", "{:.2f}", "{:.0f}", "{:.0f}"])


def report() -> Path:
    lines = ["# The seed paper's experiment in 3D (issue 20): results", "",
             "Written by `experiments/paper_3d.py --only report` from the CSVs beside it; "
             "each section says the command that made its CSV. Spreads are over packings "
             "(seeded pours): mean +- sample standard deviation (range, number of packings).",
             ""]
    packings = read_rows(EXPERIMENTS / "paper_3d_packings.csv")
    if packings:
        lines += ["## Packings (`--only pour`)", "",
                  "The paper's column poured in 3D (damped deposition behind the gate, "
                  "trimmed to H_i and settled again), cached in `configs/packings/` and "
                  "shipped.", ""]
        lines += table(
            ["seed", "spheres", "height [cm]", "solid fraction", "pour steps",
             "pour wall [s]"],
            [(r["seed"], r["grains"], r["height_cm"], r["solid_fraction"], r["pour_steps"],
              r["pour_wall_s"]) for r in packings],
            ["{:.0f}", "{:.0f}", "{:.2f}", "{:.3f}", "{:.0f}", "{:.0f}"])
    dry_rows = read_rows(EXPERIMENTS / "paper_3d_dry.csv")
    if dry_rows:
        lines += ["## Dry collapse, A = 1.72, 3D against 2D (`--only dry`)", "",
                  "3D: `configs/paper_3d_dry.toml` (no rolling resistance, walls 13.3 d "
                  "apart with wall friction 0.34). 2D: `configs/dry_collapse.toml` (discs, "
                  "rolling resistance 0.1), the same seeds. Figure: "
                  "`docs/figures/paper_3d_dry.png`.", ""]
        by_dimension = [(dim, [r for r in dry_rows if r["dimension"] == dim]) for dim in (3, 2)]
        lines += table(
            ["scene", "grains", "(L_f - L_i)/L_i", "thicker than 1.5 d", "H_f / L_i",
             "moving at end", "wall [s]"],
            [(dim, sel[0]["grains"], *(_spread([r[key] for r in sel]) for key in (
                "runout", "runout_thick", "height", "moving_fraction")),
              np.median([r["wall_s"] for r in sel])) for dim, sel in by_dimension if sel],
            ["{}D", "{:.0f}", "{}", "{}", "{}", "{}", "{:.0f} (median)"])
        lines += table(
            ["scene", "seed", "a", "(L_f - L_i)/L_i", "thicker than 1.5 d", "H_f / L_i",
             "L_f [cm]", "H_f [cm]", "moving at end"],
            [(r["dimension"], r["seed"], r["a"], r["runout"], r["runout_thick"], r["height"],
              r["L_f_cm"], r["H_f_cm"], 100 * r["moving_fraction"]) for r in dry_rows],
            ["{:.0f}D", "{:.0f}", "{:.3f}", "{:.3f}", "{:.3f}", "{:.3f}", "{:.2f}", "{:.2f}",
             "{:.1f} %"])
    settling_rows = read_rows(EXPERIMENTS / "paper_3d_settling.csv")
    if settling_rows:
        lines += ["## A sphere settling in a closed box: ten Cate et al. 2002 "
                  "(`--only settling`)", "",
                  "Peak settling velocity against the measured one (Table II's u_max / "
                  "u_inf times Table I's u_inf; experiments/data/ten_cate2002_settling.csv, "
                  "+- 1 %). The `settling` model, TRT, float32, closed box.", ""]
        lines += table(
            ["case", "Re", "cells / d", "tau", "steps", "peak [m/s]", "measured [m/s]",
             "error", "wall [s]"],
            [(r["case"], r["reynolds"], r["cells_per_d"], r["tau"], r["steps"],
              r["peak_velocity"], r["measured_peak"], 100 * r["error"], r["wall_s"])
             for r in settling_rows],
            ["{}", "{:g}", "{:g}", "{:g}", "{:.0f}", "{:.4f}", "{:.4f}", "{:+.1f} %",
             "{:.0f}"])
    perm = read_rows(bulk_permeability.CSV)
    if perm:
        (x0, lx), (y0, ly), (z0, lz) = bulk_permeability.WINDOW
        lines += ["## Permeability of the poured 3D column (`--only permeability`)", "",
                  f"A bulk window of the column, {lx:g} x {ly:g} x {lz:g} d from "
                  f"({x0:g}, {y0:g}, {z0:g}) d (1-2 d from every wall), made periodic; "
                  "grains held still, a body force along x, Darcy's law "
                  "(experiments/paper_3d_permeability.py). tau is what the viscous scenes "
                  "run at for that resolution (the lattice velocity fixes dt). "
                  "Kozeny-Carman (Carman 1937: 180) and Ergun (1952: 150) at the window's "
                  "own porosity; `short` is the 7 d window (the seam check); r_h / r scales the "
                  "footprints only.", ""]
        lines += permeability_table(perm, "r_h / r", lambda r: f"{r['radius_ratio']:g}")
    shifted = read_rows(EXPERIMENTS / "paper_3d_permeability_fluid_share.csv")
    if shifted:
        lines += ["The same window with the measurement corrected (24 Dec; `--guo-shift "
                  "fluid_share`, xla, radius ratio 1; rows in "
                  "`experiments/paper_3d_permeability_fluid_share.csv`, made by "
                  "experiments/paper_3d_permeability.py, not by this script): the solid "
                  "collision bounces off the velocity of the force each node receives, so "
                  "the held grains' covered nodes carry none of the spurious g / 2 per step "
                  "the rows above count (experiments/psm_guo_shift.md). Old beside new: "
                  "12.36 -> 9.73, 11.53 -> 8.85, 5.67 -> 5.53, 1.95 -> 1.78 (4 cells per d), "
                  "7.21 -> 5.21, 2.99 -> 2.87, 1.35 -> 1.23 (BGK) (6).", ""]
        lines += permeability_table(shifted, "Guo shift",
                                    lambda r: str(r["guo_shift"]).replace("_", " "))
    cost_rows = read_rows(EXPERIMENTS / "paper_3d_cost.csv")
    if cost_rows:
        lines += ["## Cost of the immersed 3D scene (`--only cost`)", "",
                  f"The paper's column in a reduced {COST_TANK[0] * 100:g} x "
                  f"{COST_TANK[1] * 100:g} x {COST_TANK[2] * 100:g} cm tank, warm step "
                  "(compile excluded), median of 3 calls; the projection scales the "
                  "measured step by the full tank's nodes (an upper bound: the DEM's share "
                  "does not grow with the tank).", ""]
        lines += table(
            ["fluid", "cells / d", "backend", "grid", "nodes", "dt [s]", "coupling",
             "s / step", "MLUPS", "peak RSS [MiB]", "full tank: nodes", "steps", "hours",
             "note"],
            [(r["fluid"], r["cells_per_d"], r["backend"], r["grid"], r["nodes"],
              r["time_step_s"], r["coupling"], r["s_per_step"], r["mlups"],
              r["peak_rss_mib"], r["full_nodes"], r["full_steps"], r["full_hours"],
              r.get("note", "")) for r in cost_rows],
            ["{}", "{:g}", "{}", "{}", "{:.0f}", "{:.3g}", "{}", "{:.3f}", "{:.2f}", "{:.0f}",
             "{:.0f}", "{:.0f}", "{:.1f}", "{}"])
    regime_rows = read_rows(EXPERIMENTS / "paper_3d_regimes.csv")
    if regime_rows:
        lines += ["## Regimes of the most viscous case (`--only regimes`)", "",
                  f"0.1 Pa s (1 g/(cm s)), the first {REGIME_DURATION:g} s (the flowing "
                  f"phase), {REGIME_FRAMES} frames, every packing. 3D: "
                  f"`configs/paper_3d_{REGIME_FLUID}.toml` in a reduced "
                  f"{REGIME_TANK[0] * 100:g} x {REGIME_TANK[1] * 100:g} cm tank (4 cells per "
                  "d, TRT); 2D: `configs/immersed_eta_1.toml` as shipped. RVEs: the paper's "
                  "1 cm grid, those passing the filter of `granjax analyse`; in 3D only "
                  f"centres at least {REGIME_MARGIN:g} d from the front and back walls. ST = "
                  "I / I_v = d sqrt(rho_s P) / eta_f holds no shear rate, so an RVE is in "
                  "the paper's viscous regime (ST <= 1) exactly when its contact pressure P "
                  "is below (eta_f / d)^2 / rho_s (the threshold column). The grains' own "
                  "Stokes number rho_s d |v| / (18 eta_f) is over every grain faster than "
                  f"{100 * MOVING:g} cm/s in every frame. Basal pore pressure: the excess "
                  "pressure (frame-interval means) on the two node rows above the floor "
                  "under the back half of the column, 0.05-1 s, against the buoyant weight "
                  "per area (rho_s - rho_f) g phi H_i that a fully fluid-supported column "
                  "would put there. Figure: `docs/figures/paper_3d_regimes.png`.", ""]
        by_dimension = [(dim, [r for r in regime_rows if r["dimension"] == dim])
                        for dim in (3, 2)]
        lines += table(
            ["scene", "RVE samples", "ST median", "ST 5-95 %", "ST <= 1",
             "1 < ST <= 100", "P median [Pa]", "P for ST = 1 [Pa]", "P below it",
             "grain St median", "grain St 95 %", "basal excess max [Pa]",
             "buoyant weight [Pa]"],
            [(dim, sum(r["rves"] for r in sel), _spread([r["st_median"] for r in sel]),
              f"{np.mean([r['st_p05'] for r in sel]):.2f}-"
              f"{np.mean([r['st_p95'] for r in sel]):.2f}",
              _spread([100 * r["viscous_fraction"] for r in sel]),
              _spread([100 * r["visco_inertial_fraction"] for r in sel]),
              _spread([r["p_median"] for r in sel]), sel[0]["p_threshold"],
              _spread([100 * r["below_threshold"] for r in sel]),
              _spread([r["grain_st_median"] for r in sel]),
              _spread([r["grain_st_p95"] for r in sel]),
              _spread([r["basal_excess_pa"] for r in sel]), sel[0]["buoyant_weight_pa"])
             for dim, sel in by_dimension if sel],
            ["{}D", "{:.0f}", "{}", "{}", "{} %", "{} %", "{}", "{:.3f}", "{} %", "{}",
             "{}", "{}", "{:.0f}"])
        lines += table(
            ["scene", "seed", "grains", "RVE samples", "ST median", "ST <= 1",
             "P median [Pa]", "grain St median", "basal excess max [Pa]",
             "basal min [Pa]", "front at 2 s [cm]", "tank [cm]", "wall [s]"],
            [(r["dimension"], r["seed"], r["grains"], r["rves"], r["st_median"],
              100 * r["viscous_fraction"], r["p_median"], r["grain_st_median"],
              r["basal_excess_pa"], r["basal_min_pa"], r["front_cm"], r["tank_cm"],
              r["wall_s"]) for r in regime_rows],
            ["{:.0f}D", "{:.0f}", "{:.0f}", "{:.0f}", "{:.2f}", "{:.2f} %", "{:.1f}",
             "{:.3f}", "{:.1f}", "{:.1f}", "{:.1f}", "{:.0f}", "{:.0f}"])
    path = EXPERIMENTS / "paper_3d.md"
    notes = EXPERIMENTS / "paper_3d_notes.md"
    if notes.exists():
        lines += [notes.read_text()]
    io.atomic_write_text(path, "\n".join(lines) + "\n")
    print(f"wrote {path.relative_to(ROOT)}", flush=True)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=["pour", "dry", "settling", "report"],
                        choices=["pour", "dry", "settling", "permeability", "cost",
                                 "regimes", "report"])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    args = parser.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if "pour" in args.only:
        pour(args.seeds)
    if "dry" in args.only:
        dry(args.seeds)
    if "settling" in args.only:
        settling()
    if "permeability" in args.only:
        permeability(args.seeds)
    if "cost" in args.only:
        cost()
    if "regimes" in args.only:
        regimes(args.seeds)
    if "report" in args.only:
        report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
