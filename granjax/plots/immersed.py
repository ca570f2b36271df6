"""Figures of immersed collapses: the fluid around the grains, and the cases side by side.

- `fluid_snapshot`: the frame nearest a time (default 0.3 s, the paper's Fig. 2b): fluid
  speed as a colour field with velocity arrows, the grains drawn over it as discs; below,
  the pressure averaged over the frame interval (where recorded). A 3D run is drawn in its
  mid-depth plane: the in-plane velocity there, and the spheres that plane cuts as the
  discs of their sections.
- `compare_fronts`: front position (x_f - L_i) / L_i against t for several runs (dry and
  the four viscosities) on one plot.
- `compare_deposits`: the final deposits of several runs stacked, same axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import EllipseCollection

from granjax.output import io
from granjax.output.io import atomic_savefig

CM = 100.0


def _discs(ax, position: np.ndarray, radius: np.ndarray, **style) -> None:
    diameters = 2 * radius * CM
    ax.add_collection(EllipseCollection(diameters, diameters, np.zeros_like(diameters),
                                        units="xy", offsets=position[:, :2] * CM,
                                        offset_transform=ax.transData, **style))


def mid_depth_section(u: np.ndarray, mean_p: np.ndarray | None, position: np.ndarray,
                      radius: np.ndarray, tank: np.ndarray):
    """A 3D frame cut at the node plane nearest mid-depth: the in-plane fluid velocity
    (2, nx, ny), the pressure there, and the spheres the plane cuts, as (x, y) centres with
    their section radii sqrt(r^2 - dz^2). Returns (u, mean_p, position, radius, z)."""
    nz = u.shape[-1]
    k = nz // 2
    z = (k + 0.5) * tank[2] / nz
    dz = position[:, 2] - z
    cut = np.abs(dz) < radius
    section = np.sqrt(radius[cut] ** 2 - dz[cut] ** 2)
    return (u[:2, :, :, k], None if mean_p is None else mean_p[:, :, k],
            position[cut, :2], section, z)


def fluid_snapshot(results: Path, out_dir: Path, time: float = 0.3) -> Path | None:
    """Fluid speed and grains at the frame nearest `time` [s], and below it, where the run
    recorded it, the pressure averaged over the frame interval ending there; None for a dry
    run."""
    with io.open_results(results) as fh:
        if "frames/fluid_velocity" not in fh:
            return None
        times = fh["time"][()]
        k = int(np.argmin(np.abs(times - time)))
        u = fh["frames/fluid_velocity"][k]                 # (D, nx, ny[, nz]) [m/s]
        mean_p = (fh["frames/fluid_pressure_mean"][k] if k > 0 and
                  "frames/fluid_pressure_mean" in fh else None)
        pos = fh["frames/position"][k]
        radius = fh["radius"][()]
        tank = np.asarray(fh.attrs["tank"])
        name = Path(results).stem
    plane = ""
    if u.ndim == 4:
        u, mean_p, pos, radius, z = mid_depth_section(u, mean_p, pos, radius, tank)
        plane = f", mid-depth plane z = {z * CM:.2f} cm"
    nx, ny = u.shape[1:]
    dx = tank[0] / nx
    x = (np.arange(nx) + 0.5) * dx * CM
    y = (np.arange(ny) + 0.5) * dx * CM
    speed = np.hypot(u[0], u[1])
    x_max = min(tank[0] * CM, float(np.max(pos[:, 0]) * CM * 1.6 + 3))
    rows = 1 if mean_p is None else 2
    fig, axes = plt.subplots(rows, 1, figsize=(4.0 * x_max / (tank[1] * CM) + 1.6, 4.2 * rows),
                             constrained_layout=True, squeeze=False)
    ax = axes[0, 0]
    mesh = ax.pcolormesh(x, y, speed.T, shading="auto", cmap="Blues",
                         vmax=max(float(np.percentile(speed, 99.5)), 1e-6))
    step = max(1, nx // 45)
    ax.quiver(x[::step], y[::step], u[0, ::step, ::step].T, u[1, ::step, ::step].T,
              color="0.35", width=0.0015, scale_units="xy",
              scale=float(np.percentile(speed, 99.5)) / (step * dx * CM) + 1e-12)
    _discs(ax, pos, radius, facecolors="tab:orange", edgecolors="k", linewidths=0.2)
    fig.colorbar(mesh, ax=ax, label="fluid speed [m/s]", shrink=0.8)
    ax.set_title(f"{name}: t = {times[k]:.3f} s{plane}", fontsize=10)
    if mean_p is not None:
        ax = axes[1, 0]
        # Symmetric about zero: suction blue, overpressure red; the extreme 1 % clipped.
        lim = max(float(np.percentile(np.abs(mean_p), 99.0)), 1e-9)
        mesh = ax.pcolormesh(x, y, mean_p.T, shading="auto", cmap="RdBu_r", vmin=-lim,
                             vmax=lim)
        _discs(ax, pos, radius, facecolors="none", edgecolors="k", linewidths=0.3)
        fig.colorbar(mesh, ax=ax, label="pressure, frame-interval mean [Pa]", shrink=0.8)
        ax.set_title(f"fluid pressure averaged over {times[k - 1]:.3f}-{times[k]:.3f} s "
                     "(every lattice step)", fontsize=10)
    for ax in axes[:, 0]:
        ax.set_xlim(0, x_max)
        ax.set_ylim(0, tank[1] * CM)
        ax.set_aspect("equal")
        ax.set_xlabel("x [cm]")
        ax.set_ylabel("y [cm]")
    path = Path(out_dir) / f"{name}_fluid_{times[k]:.2f}s.png"
    atomic_savefig(fig, path, dpi=130)
    plt.close(fig)
    return path


def _label(fh) -> str:
    text = fh.attrs.get("config_toml", "")
    for line in str(text).splitlines():
        if line.strip().startswith("viscosity"):
            eta = float(line.split("=")[1].split("#")[0])
            return f"eta_f = {eta * 10:g} g/(cm s)"
    return "dry"


def compare_fronts(results: Sequence[Path], path: Path) -> Path:
    """(x_f(t) - L_i)/L_i for several runs on one plot (leading grain edge)."""
    fig, ax = plt.subplots(figsize=(6, 3.8), constrained_layout=True)
    for res in results:
        with io.open_results(res) as fh:
            t = fh["time"][()]
            front = np.max(fh["frames/position"][:, :, 0] + fh["radius"][()][None], axis=1)
            length = float(fh.attrs["column_length"])
            ax.plot(t, (front - length) / length, label=_label(fh))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("(x_f - L_i) / L_i")
    ax.set_title("front position, A = 1.73 column", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    atomic_savefig(fig, path, dpi=130)
    plt.close(fig)
    return Path(path)


def compare_deposits(results: Sequence[Path], path: Path) -> Path:
    """Final deposits of several runs stacked (grains as discs), the same x axis."""
    fig, axes = plt.subplots(len(results), 1, figsize=(8, 1.9 * len(results) + 0.4),
                             constrained_layout=True, sharex=True, squeeze=False)
    reach = 0.0
    for ax, res in zip(axes[:, 0], results, strict=True):
        with io.open_results(res) as fh:
            pos = fh["frames/position"][-1]
            radius = fh["radius"][()]
            runout = float(fh["normalised_runout"][()])
            _discs(ax, pos, radius, facecolors="tab:brown", edgecolors="none")
            ax.set_title(f"{_label(fh)}: (L_f - L_i)/L_i = {runout:.2f}, "
                         f"t = {fh['time'][-1]:.2f} s", fontsize=9)
        reach = max(reach, float(np.max(pos[:, 0] + radius)))
        ax.set_aspect("equal")
        ax.set_ylim(0, 9)
        ax.set_ylabel("y [cm]")
    axes[-1, 0].set_xlim(0, reach * CM * 1.05 + 1)
    axes[-1, 0].set_xlabel("x [cm]")
    atomic_savefig(fig, path, dpi=130)
    plt.close(fig)
    return Path(path)
