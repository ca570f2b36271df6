"""Dry 2D collapses against aspect ratio, beside the published runout and height laws.

Runs the 2D dry collapse of `configs/dry_collapse.toml` (the paper's beads, e = 0.6,
mu_p = 0.34) at a = H_i / L_i = 0.5, 1, 1.73, 3, 5 with L_i fixed at 4 cm (L_i / d = 8.2, so
the tallest column stays a few hundred discs; tau_c = sqrt(H_i / g)), in a tank 1 m long and
tall enough that no deposit reaches the end wall. Two variants of the same discs:

- `rolling resistance` (mu_r = 0.1, the 2D config's value), run 10 tau_c: a stand-in for
  the side-wall friction of a quasi-2D channel, which in the experiments stops grains that
  in 2D would roll on;
- `free rolling` (mu_r = 0), run 6 tau_c: ideal 2D discs. They never come to rest (the bottom
  layer rolls like ball bearings), so these runouts are snapshots, shown for the trend.

Writes to out/dry_aspect_ratio/: `dry_aspect_ratio.csv`, `dry_aspect_ratio.md` (table with
the published values at each a) and `dry_aspect_ratio.png` (runout and height against a over
the laws of experiments/data/published_collapse_laws.toml, tags in the legend).

    .venv/bin/python experiments/dry_aspect_ratio.py [--quick]
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
import tomllib
from pathlib import Path

import matplotlib  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from _common import ROOT  # noqa: E402

from granjax.config import Document  # noqa: E402
from granjax.models import collapse  # noqa: E402
from granjax.output import io  # noqa: E402
from granjax.run import simulate  # noqa: E402

LAWS = ROOT / "experiments" / "data" / "published_collapse_laws.toml"
ASPECT_RATIOS = (0.5, 1.0, 1.73, 3.0, 5.0)
COLUMN_LENGTH = 0.04
VARIANTS = {"rolling resistance": 0.1, "free rolling": 0.0}
# to rest: 10 tau_c with rolling resistance; free discs never stop, 6 tau_c shows the trend
RUN_TIME = {"rolling resistance": 10.0, "free rolling": 6.0}  # in tau_c


def scene_document(a: float, rolling: float, run_time: float, out_dir: Path,
                   quick: bool, *, length: float = COLUMN_LENGTH, seed: int = 0,
                   frames: int = 12, tank_length: float = 1.0) -> Document:
    height = a * length
    tank_height = max(0.2, 1.25 * height)
    tau_c = math.sqrt(height / 9.81)
    data = {
        "scene": {"kind": "dry_collapse", "dimension": 2,
                  "name": f"a{a:g}_mur{rolling:g}" + (
                      "" if (length, seed) == (COLUMN_LENGTH, 0) else f"_L{length:g}_s{seed}"),
                  "dtype": "float32"},
        "tank": {"length": tank_length, "height": tank_height},
        "column": {"length": length, "height": height, "packing_seed": seed,
                   "packing_cache": str(ROOT / "out" / "packings")},
        "particles": {"radius": 2.45e-3, "radius_spread": 4e-5, "density": 1180.0},
        "contact": {"normal_stiffness": 6.0e5, "restitution": 0.6, "friction": 0.34,
                    "wall_friction": 0.34, "rolling_friction": rolling},
        "run": {"duration": (1.5 if quick else run_time) * tau_c, "frames": frames,
                "out_dir": str(out_dir)},
    }
    return Document(data, source=f"dry_aspect_ratio a = {a:g}")


def law_value(law: dict, a: float, anchor: tuple[float, float] | None = None) -> float:
    """A law's value at a (nan outside its range); proportionality laws pass through anchor."""
    if not law["a_min"] <= a < law["a_max"]:
        return math.nan
    prefactor = law["prefactor"]
    if isinstance(prefactor, str):
        if anchor is None:
            return math.nan
        a0, v0 = anchor
        prefactor = v0 / a0 ** law["exponent"]
    return prefactor * a ** law["exponent"]


def short_source(law: dict) -> str:
    """'Lube 2005', 'Balmforth & Kerswell 2005', 'true-2D rods'."""
    if "arXiv" in law["source"]:
        return "true-2D rods"
    text = law["source"].split(",")[0]
    year = next((w for w in law["source"].replace(",", " ").split() if w.isdigit()
                 and len(w) == 4), "")
    return text if year in text else f"{text} {year}"


def run_all(out_dir: Path, quick: bool) -> list[dict]:
    rows = []
    for variant, rolling in VARIANTS.items():
        for a in ASPECT_RATIOS:
            doc = scene_document(a, rolling, RUN_TIME[variant], out_dir, quick)
            sim, settings = collapse.build(doc)
            t0 = time.perf_counter()
            path = simulate.run(sim, out_dir, progress=False, make_plots=(a == 1.73))
            with io.open_results(path) as fh:
                a_measured = float(fh.attrs["aspect_ratio"])
                speed = np.linalg.norm(fh["frames/velocity"][-1], axis=-1)
                rows.append({
                    "variant": variant, "rolling_friction": rolling, "a_target": a,
                    "a": a_measured, "particles": int(fh["radius"].shape[0]),
                    "runout": float(fh["normalised_runout"][()]),
                    "height": float(fh["normalised_height"][()]),
                    "L_f_cm": 100 * float(fh["runout"][()]),
                    "H_f_cm": 100 * float(fh["final_height"][()]),
                    "t_end_tau_c": float(fh["time"][-1]) / float(fh.attrs["collapse_time"]),
                    "moving_fraction": float(np.mean(speed > 0.01)),
                    "wall_s": time.perf_counter() - t0,
                })
            print(f"{variant:>18s} a = {a_measured:5.2f}: (L_f-L_i)/L_i = "
                  f"{rows[-1]['runout']:5.2f}, H_f/L_i = {rows[-1]['height']:5.2f} "
                  f"({rows[-1]['particles']} discs, {rows[-1]['wall_s']:.0f} s)", flush=True)
    return rows


def write_table(rows: list[dict], laws: list[dict], out_dir: Path) -> Path:
    io.write_csv(out_dir / "dry_aspect_ratio.csv", rows)
    runout_laws = [law for law in laws if law["quantity"] == "runout"
                   and not isinstance(law["prefactor"], str)]
    names = []
    for law in runout_laws:
        name = f"{short_source(law)} [{law['tag']}]"
        if name not in names:
            names.append(name)
    lines = ["| variant | a | discs | (L_f-L_i)/L_i | H_f/L_i | moving at end | "
             + " | ".join(names) + " |",
             "|---|---|---|---|---|---|" + "---|" * len(names)]
    for r in rows:
        published = []
        for name in names:
            vals = [law_value(law, r["a"]) for law in runout_laws
                    if f"{short_source(law)} [{law['tag']}]" == name]
            vals = [v for v in vals if not math.isnan(v)]
            published.append(f"{vals[0]:.2f}" if vals else "-")
        lines.append(f"| {r['variant']} | {r['a']:.2f} | {r['particles']:.0f} | "
                     f"{r['runout']:.2f} | {r['height']:.2f} | "
                     f"{100 * r['moving_fraction']:.0f} % | " + " | ".join(published) + " |")
    path = out_dir / "dry_aspect_ratio.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def plot(rows: list[dict], laws: list[dict], out_dir: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), constrained_layout=True)
    a_grid = np.geomspace(0.3, 8, 200)
    styles = {"free rolling": ("o", "tab:blue"), "rolling resistance": ("s", "tab:orange")}
    for ax, quantity, key, label, corner in (
            (axes[0], "runout", "runout", "(L_f - L_i) / L_i", "lower right"),
            (axes[1], "height", "height", "H_f / L_i", "upper left")):
        for k, law in enumerate(law for law in laws if law["quantity"] == quantity):
            anchor_rows = [r for r in rows if r["variant"] == "rolling resistance"
                           and law["a_min"] <= r["a"] < law["a_max"]]
            anchor = (anchor_rows[0]["a"], anchor_rows[0][key]) if anchor_rows else None
            values = np.array([law_value(law, a, anchor) for a in a_grid])
            if np.all(np.isnan(values)):
                continue
            slope_only = isinstance(law["prefactor"], str)
            ax.plot(a_grid, values, ls=":" if slope_only else "-", lw=1.2,
                    color=plt.cm.tab10((k + 2) % 10),
                    label=f"{short_source(law)} a^{law['exponent']:.2g}"
                          f"{' (slope only)' if slope_only else ''} [{law['tag']}]")
        for variant, (marker, colour) in styles.items():
            sel = [r for r in rows if r["variant"] == variant]
            ax.plot([r["a"] for r in sel], [r[key] for r in sel], marker, color=colour,
                    ms=7, mec="k", label=f"granjax 2D, {variant} "
                    f"(mu_r = {VARIANTS[variant]:g})", zorder=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ticks = [0.5, 1, 2, 3, 5]
        ax.set_xticks(ticks, [f"{x:g}" for x in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("a = H_i / L_i")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6.5, loc=corner, framealpha=0.85)
    axes[0].set_title(f"dry 2D collapse, L_i = {COLUMN_LENGTH * 100:g} cm "
                      f"(L_i/d = {COLUMN_LENGTH / 4.9e-3:.1f}), mu_p = 0.34, e = 0.6",
                      fontsize=9)
    path = out_dir / "dry_aspect_ratio.png"
    fig.savefig(path, dpi=140)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1.5 tau_c only (smoke test)")
    parser.add_argument("--out", default=str(ROOT / "out" / "dry_aspect_ratio"))
    parser.add_argument("--replot", action="store_true",
                        help="redraw table and figure from the CSV of an earlier run")
    args = parser.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    laws = tomllib.loads(LAWS.read_text())["law"]
    if args.replot:
        with open(out_dir / "dry_aspect_ratio.csv") as fh:
            rows = [{k: (v if k == "variant" else float(v)) for k, v in r.items()}
                    for r in csv.DictReader(fh)]
    else:
        rows = run_all(out_dir, args.quick)
    print(write_table(rows, laws, out_dir).read_text())
    print(f"wrote {plot(rows, laws, out_dir)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
