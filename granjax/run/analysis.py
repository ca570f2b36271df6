"""Local rheology of recorded collapse runs: HDF5 frames to per-RVE samples, fits and figures.

The seed paper's analysis, end to end. A results file written by `granjax run` holds frames of
particle positions, velocities and the contact list (force on i from j and the branch vector);
`analyse_run` coarse-grains every frame, or consecutive windows of `window` frames averaged
with `granjax.rheology.coarse_grain.coarse_grain_window`, on the paper's grid of 1 cm RVEs
covering the tank, and evaluates every local quantity of `granjax.rheology.local_rheology`: P,
tau, mu from the contact stress; I, I_v (with the run's fluid viscosity, 0 when dry), ST, St_M,
G; the total-stress versions P_T, tau_T, mu_T, G_T with the kinetic stress; granular
temperature T and solid fraction phi. The result is a flat table of RVE samples (`RVEData`),
one row per (window, node), tagged with the run, its viscosity and the time, with the mask of
the RVEs that pass the documented filter (`granjax.rheology.fit.select_rves`: >= 10 particles,
phi >= half random close packing, P > 0, G >= 1e-3).

The coarse-graining of a chunk of windows is one jitted, vmapped call (`frames_per_chunk`
windows at a time, the last chunk padded so nothing recompiles), reading only that chunk from
the file, so memory is bounded whatever the run's length. 2D runs are per `disc_depth` of the
discs (the `[particles].disc_depth` of the run's config): the coarse-grainer divides masses
and forces by it, so densities are kg/m^3 and stresses Pa. The particle density rho_s is
recovered from the recorded masses and radii, and d is the mean diameter (the paper's
"averaged particle diameter").

`write_report` turns one or several runs (different viscosities) into the paper's figures
(Figs. 2c,d, 3, 4, 5, 6, 7 via `granjax.plots.rheology`), the fits of the four laws
(mu(I), mu(I_v), mu(K), mu_T(G_T)) on the same samples with their residuals overall and per
viscosity, next to the paper's (mu_c, mu_F, G_0) = (0.34, 0.7, 0.054), as markdown and CSV, and
an HDF5 of the per-RVE samples. It is what `granjax analyse` runs.

`basal_pore_pressure` reads the recorded fluid pressure at the floor under a column, where
Rondon et al. (2011) measured the pore pressure of loose and dense collapses
(`experiments/packing_density.md`, `tests/test_pore_pressure.py`).
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from io import StringIO
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from granjax import rheology
from granjax.config import ConfigError, Document
from granjax.output import io
from granjax.plots import rheology as plots
from granjax.rheology import coarse_grain as cg
from granjax.rheology import fit

CHUNK_BYTES = 2 * 1024**3     # the kernel weights of one chunk of windows, about
# The seed paper's fitted mu_T(G_T) constants (its Eq. for mu_T).
PAPER_MU_T = {"mu_c": 0.34, "mu_f": 0.7, "g_0": 0.054}
# mu(I_v) refitted on the viscous-regime samples only (granjax.rheology.fit.viscous_regime).
MU_IV_VISCOUS = "mu(I_v), viscous regime"
# Fewest samples a law is fitted to.
MIN_FIT_SAMPLES = 8
# Time of the paper's field snapshots (Fig. 2c,d) [s].
PAPER_FIELD_TIME = 0.3
# The paper's five cases: dry and eta_f = 1e-4, 1e-3, 0.02, 0.1 Pa s (0.001 ... 1 g/(cm s)).
PAPER_VISCOSITIES = (0.0, 1e-4, 1e-3, 0.02, 0.1)
# The viscous case of the paper's Fig. 5b, 1 g/(cm s) [Pa s].
FIG5B_VISCOSITY = 0.1
# A dry run sits in air in the (St, r) map of Fig. 3 (eta_f = 0 would put it at infinity).
AIR_VISCOSITY = 1.8e-5  # [Pa s]
AIR_DENSITY = 1.2       # [kg/m^3]

_FRAME_DATASETS = ("position", "velocity", "contact_i", "contact_j", "contact_force",
                   "contact_branch", "contact_valid")


# ---------------------------------------------------------------- reading a run


@dataclass(frozen=True)
class RunInfo:
    """What the analysis needs to know about one recorded run (SI units)."""

    path: str
    name: str
    dimension: int
    n_frames: int
    tank: tuple[float, ...]          # [m]
    viscosity: float                 # eta_f [Pa s], 0 when dry
    fluid_density: float             # rho_f [kg/m^3], 0 when dry
    particle_density: float          # rho_s [kg/m^3], from the recorded masses and radii
    diameter: float                  # mean d [m]
    disc_depth: float                # 2D depth the masses refer to [m] (1 in 3D)
    friction: float                  # particle friction mu_p (nan if unknown)
    column_length: float             # L_i [m]
    column_height: float             # H_i [m]

    @property
    def label(self) -> str:
        """Legend label: the viscosity in the paper's g/(cm s)."""
        if self.viscosity == 0:
            return "dry"
        return rf"$\eta_f$ = {10 * self.viscosity:g} g/(cm s)"


def basal_pore_pressure(fh: h5py.File, x_max: float | None = None, rows: int = 2, *,
                        mean: bool = True) -> np.ndarray | None:
    """Fluid pressure [Pa] per frame (excess over the fluid at rest, c_s^2 (rho - rho_f)),
    averaged over the `rows` node rows next to the floor for x < `x_max` [m] (default: half
    the initial column, which stays under grains while the column collapses). None for a dry
    run.

    `mean`: the pressure averaged over every lattice step of each frame interval
    (`frames/fluid_pressure_mean`, where the run recorded it), in which the lattice's sound
    waves average out; else (or for a file without it) the pressure at the frame's instant.
    """
    key = "frames/fluid_pressure_mean" if mean and "frames/fluid_pressure_mean" in fh \
        else "frames/fluid_pressure"
    if key not in fh:
        return None
    pressure = fh[key]                                  # (F, nx, ny[, nz]), interior nodes
    dx = float(fh.attrs["tank"][0]) / pressure.shape[1]
    x_max = 0.5 * float(fh.attrs["column_length"]) if x_max is None else x_max
    floor = np.asarray(pressure[:, :max(1, int(x_max / dx)), :rows])  # 3D: the whole depth
    return floor.mean(axis=tuple(range(1, floor.ndim)))


def _dataset(fh: h5py.File, path: str, name: str) -> np.ndarray | h5py.Dataset:
    if name not in fh:
        raise ConfigError(f"{path}: dataset '{name}' is missing (not a granjax collapse run?)")
    return fh[name]


def _check_layout(fh: h5py.File, path: str) -> None:
    """The datasets the coarse-graining reads have the layout docs/output.md gives (F frames,
    N grains, C slots, D = 2 or 3), real numbers where numbers are meant, finite positive
    radii and masses; else a one-line ConfigError naming the dataset."""
    def check(name: str, kinds: str, ndim: int, **known: int) -> tuple[int, ...]:
        ds = fh[name]
        if not isinstance(ds, h5py.Dataset) or ds.dtype.kind not in kinds or ds.ndim != ndim:
            raise ConfigError(f"{path}: dataset '{name}' is {getattr(ds, 'dtype', 'a group')}"
                              f" {getattr(ds, 'shape', '')}, expected a {ndim}-D array of "
                              f"{'integers' if kinds == 'iu' else 'numbers'} (docs/output.md)")
        for axis, n in known.items():
            if ds.shape[int(axis[1:])] != n:
                raise ConfigError(f"{path}: dataset '{name}' has shape {ds.shape}: axis "
                                  f"{axis[1:]} should be {n} like the datasets before it")
        return ds.shape
    (f,) = check("time", "fiu", 1)
    _, n, d = check("frames/position", "f", 3, a0=f)
    if d not in (2, 3) or f == 0 or n == 0:
        raise ConfigError(f"{path}: frames/position has shape {(f, n, d)}, expected "
                          "(frames >= 1, grains >= 1, 2 or 3)")
    check("frames/velocity", "f", 3, a0=f, a1=n, a2=d)
    _, c = check("frames/contact_i", "iu", 2, a0=f)
    check("frames/contact_j", "iu", 2, a0=f, a1=c)
    check("frames/contact_valid", "biu", 2, a0=f, a1=c)
    for name in ("frames/contact_force", "frames/contact_branch"):
        check(name, "f", 3, a0=f, a1=c, a2=d)
    for name in ("radius", "mass"):
        check(name, "f", 1, a0=n)
        values = np.asarray(fh[name][()])
        if not np.all(np.isfinite(values) & (values > 0)):
            raise ConfigError(f"{path}: dataset '{name}' holds values that are not finite "
                              "and > 0")


def read_run_info(fh: h5py.File, path: str | Path) -> RunInfo:
    """RunInfo from an open results file; a missing dataset or attribute, or one of another
    layout, is a one-line ConfigError."""
    path = str(path)
    for name in ("time", "radius", "mass") + tuple(f"frames/{k}" for k in _FRAME_DATASETS):
        _dataset(fh, path, name)
    _check_layout(fh, path)
    text = str(fh.attrs.get("config_toml", ""))
    if not text.strip() and "frames/fluid_velocity" in fh:
        # without its config an immersed run would read as dry (viscosity 0): refuse
        raise ConfigError(f"{path}: an immersed run stored without its config_toml: the "
                          "fluid viscosity is unknown (pass config_text to simulate.run)")
    config = Document.from_text(text, f"{path}: config_toml attribute")
    dim = int(fh.attrs.get("dimension", fh["frames/position"].shape[-1]))
    if "tank" not in fh.attrs:
        raise ConfigError(f"{path}: attribute 'tank' is missing (not a granjax collapse run?)")
    # the run's own tables, read for the few values analysis needs (not finished: the
    # run's reader validated the rest when it ran)
    fluid = config.section("fluid")
    particles = config.section("particles")
    scene = config.section("scene")
    contact = config.section("contact")
    if scene.string("kind", "").startswith("immersed") and not fluid.has("viscosity"):
        raise ConfigError(f"{path}: immersed run without [fluid].viscosity in config_toml")
    viscosity = fluid.number("viscosity", 0.0, lo=0.0, unit="Pa s")
    disc_depth = (particles.number("disc_depth", 1.0, lo=0.0, lo_open=True, unit="m")
                  if dim == 2 else 1.0)
    radius = np.asarray(fh["radius"][()], float)
    mass = np.asarray(fh["mass"][()], float)
    volume = np.asarray(cg.particle_volume(radius, dim)) * disc_depth
    return RunInfo(
        path=path, name=scene.string("name", Path(path).stem), dimension=dim,
        n_frames=int(fh["time"].shape[0]),
        tank=tuple(float(v) for v in np.atleast_1d(fh.attrs["tank"])),
        viscosity=viscosity,
        fluid_density=(fluid.number("density", 1000.0, lo=0.0, lo_open=True, unit="kg/m^3")
                       if viscosity > 0 else 0.0),
        particle_density=float(np.mean(mass / volume)), diameter=float(2 * np.mean(radius)),
        disc_depth=disc_depth,
        friction=contact.friction("friction") if contact.has("friction") else math.nan,
        column_length=float(fh.attrs.get("column_length", math.nan)),
        column_height=float(fh.attrs.get("column_height", math.nan)))


# ---------------------------------------------------------------- per-RVE samples


@dataclass(frozen=True)
class RVEData:
    """Flat per-RVE samples of one or several runs (1-D arrays of equal length, except
    `position` (n, D)). Rows of one run are ordered (window, node) in the grid's C order.

    Units: time [s], position [m], pressure/stresses [Pa], shear_rate [1/s],
    granular_temperature [m^2/s^2], viscosity [Pa s]; the rest is dimensionless.
    """

    run: np.ndarray                  # index of the run in the analysed list
    viscosity: np.ndarray            # eta_f of the run
    time: np.ndarray                 # window mean time
    window: np.ndarray               # window index within the run
    position: np.ndarray             # RVE centre
    solid_fraction: np.ndarray
    particle_count: np.ndarray
    shear_rate: np.ndarray
    granular_temperature: np.ndarray
    pressure: np.ndarray             # P (contact)
    shear_stress: np.ndarray         # tau (contact)
    friction: np.ndarray             # mu
    inertial: np.ndarray             # I
    viscous: np.ndarray              # I_v
    stokes: np.ndarray               # ST = I / I_v (inf dry)
    modified_stokes: np.ndarray      # St_M = I^2 / I_v
    g: np.ndarray                    # G(I, I_v)
    pressure_total: np.ndarray       # P_T
    shear_stress_total: np.ndarray   # tau_T
    friction_total: np.ndarray       # mu_T
    inertial_total: np.ndarray       # I from P_T
    viscous_total: np.ndarray        # I_v from P_T
    g_total: np.ndarray              # G_T
    selected: np.ndarray             # passes fit.select_rves

    def __len__(self) -> int:
        return int(self.run.size)

    def take(self, mask: np.ndarray) -> RVEData:
        """The rows where `mask` is True."""
        return RVEData(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    def selected_only(self) -> RVEData:
        """The RVEs that pass the filter."""
        return self.take(np.asarray(self.selected, bool))

    @staticmethod
    def concatenate(parts: Sequence[RVEData]) -> RVEData:
        return RVEData(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                          for f in fields(RVEData)})

    def law_data(self) -> fit.LawData:
        """The selected samples as `granjax.rheology.fit.LawData`, grouped by run."""
        s = self.selected_only()
        return fit.LawData(inertial=s.inertial.astype(float), viscous=s.viscous.astype(float),
                           g_total=s.g_total.astype(float), friction=s.friction.astype(float),
                           friction_total=s.friction_total.astype(float),
                           group=s.run.astype(int))


@functools.partial(jax.jit, static_argnums=0)
def _rheology_of_windows(spec: cg.CoarseGrainSpec, nodes: Array, particles: cg.Particles,
                         contacts: cg.Contacts, diameter: Array, particle_density: Array,
                         viscosity: Array):
    """Fields and local rheology of a chunk of windows (leading axes: window, frame)."""
    def one(p: cg.Particles, c: cg.Contacts):
        f = cg.coarse_grain_window(spec, nodes, p, c)
        rate = cg.shear_rate(f.velocity_gradient)
        rh = rheology.local_rheology(f.contact_stress, f.kinetic_stress, rate, diameter,
                                     particle_density, viscosity)
        return f.solid_fraction, f.particle_count, rate, f.granular_temperature, rh

    return jax.vmap(one)(particles, contacts)


def rve_nodes(info: RunInfo, spacing: float = 0.01,
              dtype: jnp.dtype = jnp.float32) -> tuple[Array, tuple[int, ...]]:
    """The paper's RVE grid: cubic cells of side `spacing` [m] covering the whole tank."""
    return cg.rve_grid(np.zeros(len(info.tank)), np.asarray(info.tank), spacing, dtype=dtype)


def analyse_run(path: str | Path, spec: cg.CoarseGrainSpec | None = None,
                spacing: float = 0.01, window: int = 1, frames_per_chunk: int = 8,
                run_index: int = 0, min_particles: int = fit.MIN_PARTICLES,
                min_solid_fraction: float | None = None, min_g: float = fit.MIN_G
                ) -> tuple[RunInfo, RVEData, tuple[int, ...]]:
    """Coarse-grain a results file and compute the local rheology of every RVE.

    spec: coarse-graining choices (default: Gaussian, w = 5 mm, with the run's disc_depth);
    spacing: RVE side [m] (paper: 1 cm); window: frames averaged per sample (1: every frame;
    the trailing frames that do not fill a window are dropped); frames_per_chunk: windows
    coarse-grained per jitted call (memory bound). Returns (info, samples, grid shape).
    """
    if window < 1 or frames_per_chunk < 1:
        raise ConfigError(f"window = {window} and frames_per_chunk = {frames_per_chunk} "
                          "must be >= 1")
    with io.open_results(path) as fh:
        info = read_run_info(fh, path)
        spec = spec or cg.CoarseGrainSpec()
        spec = replace(spec, disc_depth=info.disc_depth)
        n_windows = info.n_frames // window
        if n_windows == 0:
            raise ConfigError(f"{path}: {info.n_frames} frames, fewer than window = {window}")
        dtype = fh["frames/position"].dtype
        nodes, shape = rve_nodes(info, spacing, dtype)
        radius = np.asarray(fh["radius"][()], dtype)
        mass = np.asarray(fh["mass"][()], dtype)
        times = np.asarray(fh["time"][()], float)
        # Each window holds node x (grain + contact) kernel weights, a few arrays of them:
        # a paper-scale 3D run (5,320 RVEs, 3,486 spheres, 28k contacts) needs ~1 GB per
        # frame, so the chunk shrinks to stay near CHUNK_BYTES (8 frames took 12 GB).
        per_frame = (nodes.size // nodes.shape[-1]) * (radius.size + fh["frames/contact_i"]
                                                       .shape[-1]) * 8 * 6 * window
        chunk = max(1, min(frames_per_chunk, n_windows, CHUNK_BYTES // max(per_frame, 1)))
        parts = []
        for start in range(0, n_windows, chunk):
            stop = min(start + chunk, n_windows)
            sl = slice(start * window, stop * window)
            data = {k: np.asarray(fh[f"frames/{k}"][sl]) for k in _FRAME_DATASETS}
            pad = chunk - (stop - start)
            if pad:  # repeat the last window so every call has the same shape
                data = {k: np.concatenate([v] + [v[-window:]] * pad) for k, v in data.items()}

            def windows(a: np.ndarray) -> np.ndarray:
                return a.reshape((chunk, window) + a.shape[1:])

            n_particles = data["position"].shape[1]
            particles = cg.Particles(
                windows(data["position"]), windows(data["velocity"]),
                np.broadcast_to(radius, (chunk, window, n_particles)),
                np.broadcast_to(mass, (chunk, window, n_particles)))
            contacts = cg.Contacts(windows(data["contact_i"]), windows(data["contact_j"]),
                                   windows(data["contact_force"]),
                                   windows(data["contact_branch"]),
                                   windows(data["contact_valid"]))
            out = _rheology_of_windows(
                spec, nodes, cg.Particles(*(jnp.asarray(a) for a in particles)),
                cg.Contacts(*(jnp.asarray(a) for a in contacts)),
                jnp.asarray(info.diameter, dtype), jnp.asarray(info.particle_density, dtype),
                jnp.asarray(info.viscosity, dtype))
            out = jax.tree_util.tree_map(lambda a, n=stop - start: np.asarray(a)[:n], out)
            parts.append(out)
    phi, count, rate, temperature, rh = jax.tree_util.tree_map(
        lambda *a: np.concatenate(a), *parts)
    n_nodes = nodes.shape[0]
    window_time = times[: n_windows * window].reshape(n_windows, window).mean(axis=1)

    def flat(a: np.ndarray) -> np.ndarray:
        return np.asarray(a).reshape(n_windows * n_nodes)

    g = flat(rh.g)
    selected = fit.select_rves(flat(count), flat(phi), flat(rh.pressure), g, info.dimension,
                               min_particles, min_solid_fraction, min_g)
    n = n_windows * n_nodes
    samples = RVEData(
        run=np.full(n, run_index, np.int32), viscosity=np.full(n, info.viscosity),
        time=np.repeat(window_time, n_nodes), window=np.repeat(np.arange(n_windows), n_nodes),
        position=np.tile(np.asarray(nodes), (n_windows, 1)),
        solid_fraction=flat(phi), particle_count=flat(count), shear_rate=flat(rate),
        granular_temperature=flat(temperature), pressure=flat(rh.pressure),
        shear_stress=flat(rh.shear_stress), friction=flat(rh.friction),
        inertial=flat(rh.inertial), viscous=flat(rh.viscous), stokes=flat(rh.stokes),
        modified_stokes=flat(rh.modified_stokes), g=g, pressure_total=flat(rh.pressure_total),
        shear_stress_total=flat(rh.shear_stress_total),
        friction_total=flat(rh.friction_total), inertial_total=flat(rh.inertial_total),
        viscous_total=flat(rh.viscous_total), g_total=flat(rh.g_total), selected=selected)
    return info, samples, shape


def _reading(path: str | Path):
    """A damaged results file is bad input: one line naming the file, exit 2."""
    return io.reading_input(path, "a granjax collapse results file")


def analyse_runs(paths: Sequence[str | Path], **kwargs
                 ) -> tuple[list[RunInfo], RVEData, list[tuple[int, ...]]]:
    """`analyse_run` on several files, runs ordered by viscosity (dry first); the samples'
    `run` column indexes the returned list."""
    infos = []
    for p in paths:
        with io.open_results(p) as fh, _reading(p):
            infos.append(read_run_info(fh, p))
    order = sorted(range(len(paths)), key=lambda k: (infos[k].viscosity, infos[k].name))
    results, shapes, parts = [], [], []
    for index, k in enumerate(order):
        with _reading(paths[k]):
            info, samples, shape = analyse_run(paths[k], run_index=index, **kwargs)
        results.append(info)
        parts.append(samples)
        shapes.append(shape)
    return results, RVEData.concatenate(parts), shapes


# ---------------------------------------------------------------- fits and tables


@dataclass(frozen=True)
class LawComparison:
    """Every law fitted to the same selected samples, the paper's law with its constants,
    and mu_T(G_T) fitted per run."""

    fits: dict[str, fit.LawFit]
    paper: fit.LawFit                 # mu_T(G_T) at (0.34, 0.7, 0.054), not fitted
    mu_t_per_run: dict[int, fit.LawFit]
    viscous_samples: int = 0          # samples in fit.viscous_regime (refit if enough)


def compare_laws(samples: RVEData, iterations: int = 300) -> LawComparison:
    """Fit mu(I), mu(I_v), mu(K) (to mu) and mu_T(G_T) (to mu_T) on the selected samples,
    with RMS / R^2 overall and per run; mu(I_v) again on the viscous-regime samples alone
    (`fit.viscous_regime`: ST < 1 and I_v < 0.1, where Boyer et al. measured it; when at
    least MIN_FIT_SAMPLES are there); and the paper's law evaluated with its constants."""
    data = samples.law_data()
    if data.friction.size < MIN_FIT_SAMPLES:
        raise ConfigError(f"only {data.friction.size} RVEs pass the filter: too few to fit")
    fits = fit.fit_laws(data, iterations=iterations)
    viscous = fit.viscous_regime(data)
    if viscous.friction.size >= MIN_FIT_SAMPLES:
        fits[MU_IV_VISCOUS] = replace(fit.fit_law(fit.mu_iv_law(), viscous,
                                                  iterations=iterations), law=MU_IV_VISCOUS)
    law = fit.mu_t_law()
    paper = fit.fit_law(law, data, iterations=0, init=PAPER_MU_T)
    per_run = fit.fit_law_per_group(law, data, iterations=iterations)
    return LawComparison(fits=fits, paper=replace(paper, law="mu_T(G_T), paper constants"),
                         mu_t_per_run=per_run, viscous_samples=int(viscous.friction.size))


def _params_text(params: Mapping[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in params.items())


def fits_markdown(comparison: LawComparison, infos: Sequence[RunInfo]) -> str:
    """The fits table: fitted (mu_c, mu_F, G_0) beside the paper's, and each law's residuals
    on the same samples, overall and per viscosity."""
    mu_t = comparison.fits["mu_T(G_T)"]
    lines = ["# Fits of the rheology laws to the coarse-grained collapse data", "",
             "Runs: " + ", ".join(f"{i.name} ({i.label.replace('$', '')})" for i in infos), "",
             "## mu_T(G_T) = mu_c + (mu_F - mu_c) / (1 + G_0 / G_T)", "",
             "| | mu_c | mu_F | G_0 | n | RMS | R^2 |", "|---|---|---|---|---|---|---|",
             f"| paper | {PAPER_MU_T['mu_c']} | {PAPER_MU_T['mu_f']} | {PAPER_MU_T['g_0']} "
             f"| {comparison.paper.overall.n} | {comparison.paper.overall.rms:.4f} "
             f"| {comparison.paper.overall.r2:.3f} |",
             f"| fitted, all runs | {mu_t.params['mu_c']:.4g} | {mu_t.params['mu_f']:.4g} "
             f"| {mu_t.params['g_0']:.4g} | {mu_t.overall.n} | {mu_t.overall.rms:.4f} "
             f"| {mu_t.overall.r2:.3f} |"]
    for g, f in comparison.mu_t_per_run.items():
        lines.append(f"| fitted, {infos[g].name} | {f.params['mu_c']:.4g} "
                     f"| {f.params['mu_f']:.4g} | {f.params['g_0']:.4g} | {f.overall.n} "
                     f"| {f.overall.rms:.4f} | {f.overall.r2:.3f} |")
    lines += ["", "## Residuals of each law on the same samples (fitted to all runs at once)",
              "", "mu(I), mu(I_v), mu(K) predict the contact friction mu; mu_T(G_T) predicts "
              "the total-stress friction mu_T (seed paper Figs. 4, 5).", "",
              "| law | parameters | run | n | RMS | R^2 |", "|---|---|---|---|---|---|"]
    viscosities = {i.viscosity for i in infos}
    if len(viscosities) < 2:
        lines[-3:-3] = ["Only one viscosity: this cannot test whether a law collapses "
                        "several viscosities.", ""]
    if viscosities == {0.0}:
        lines[-3:-3] = ["Dry runs only: I_v = 0, so mu(I_v) reduces to a constant and "
                        "mu(K) to mu(I).", ""]
    if MU_IV_VISCOUS not in comparison.fits:
        lines[-3:-3] = [f"mu(I_v) on the viscous regime alone (ST = I/I_v < "
                        f"{fit.VISCOUS_STOKES_MAX:g}, I_v < {fit.VISCOUS_NUMBER_MAX:g}): "
                        f"{comparison.viscous_samples} samples, fewer than {MIN_FIT_SAMPLES}, "
                        "not fitted; the all-sample mu(I_v) below is outside the law's "
                        "regime.", ""]
    outside = MU_IV_VISCOUS not in comparison.fits
    for f in list(comparison.fits.values()) + [comparison.paper]:
        # An all-sample mu(I_v) far outside the viscous regime can have RMS >> 1 (its I_v
        # term grows without bound): the row says so where the number is read.
        label = f"{f.law}, outside its regime" if outside and f.law == "mu(I_v)" else f.law
        lines.append(f"| {label} | {_params_text(f.params)} | all | {f.overall.n} "
                     f"| {f.overall.rms:.4f} | {f.overall.r2:.3f} |")
        for g, st in f.per_group.items():
            lines.append(f"| | | {infos[g].name} | {st.n} | {st.rms:.4f} | {st.r2:.3f} |")
    return "\n".join(lines) + "\n"


def write_fits_csv(path: str | Path, comparison: LawComparison,
                   infos: Sequence[RunInfo]) -> Path:
    """One row per (law, run or 'all'): parameters, n, RMS, R^2 (written atomically)."""
    fh = StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["law", "fit_scope", "run", "viscosity_pa_s", "n", "rms", "r2", "parameters"])
    rows = [(f, "all runs") for f in comparison.fits.values()]
    rows.append((comparison.paper, "paper constants"))
    for f, scope in rows:
        w.writerow([f.law, scope, "all", "", f.overall.n, f"{f.overall.rms:.6g}",
                    f"{f.overall.r2:.6g}", _params_text(f.params)])
        for g, st in f.per_group.items():
            w.writerow([f.law, scope, infos[g].name, infos[g].viscosity, st.n,
                        f"{st.rms:.6g}", f"{st.r2:.6g}", ""])
    for g, f in comparison.mu_t_per_run.items():
        w.writerow([f.law, "this run", infos[g].name, infos[g].viscosity, f.overall.n,
                    f"{f.overall.rms:.6g}", f"{f.overall.r2:.6g}", _params_text(f.params)])
    return io.atomic_write_text(path, fh.getvalue())


def write_samples_h5(path: str | Path, samples: RVEData, infos: Sequence[RunInfo],
                     shapes: Sequence[tuple[int, ...]], spacing: float) -> Path:
    """The per-RVE samples (all RVEs, with the `selected` mask) and the runs' parameters,
    written atomically."""
    with io.atomic_h5(path) as fh:
        fh.attrs["rve_spacing"] = spacing
        fh.attrs["description"] = ("per-RVE coarse-grained rheology; SI units; rows ordered "
                                   "(run, window, node); see granjax.run.analysis.RVEData")
        for f in fields(RVEData):
            fh.create_dataset(f.name, data=np.asarray(getattr(samples, f.name)),
                              compression="gzip", compression_opts=4)
        runs = fh.create_group("runs")
        for k, (info, shape) in enumerate(zip(infos, shapes, strict=True)):
            grp = runs.create_group(f"{k:02d}")
            for f in fields(RunInfo):
                grp.attrs[f.name] = getattr(info, f.name)
            grp.attrs["grid_shape"] = shape
    return Path(path)


# ---------------------------------------------------------------- figures


def _finite_positive(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(arrays[0].shape, bool)
    for a in arrays:
        ok &= np.isfinite(a)
    return ok & (arrays[0] > 0)


def field_at(samples: RVEData, run: int, shape: tuple[int, ...], time: float,
             name: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A field on the RVE grid of one run at the window nearest `time` (2D; a 3D run gives
    its mid-depth slice), NaN where the RVE fails the filter. Returns (t, x, y, values)."""
    rows = samples.run == run
    part = samples.take(rows)
    windows = np.unique(part.window)
    t_w = np.array([part.time[part.window == w][0] for w in windows])
    w = windows[int(np.argmin(np.abs(t_w - time)))]
    sel = part.window == w
    values = np.where(part.selected[sel], getattr(part, name)[sel], np.nan).reshape(shape)
    pos = part.position[sel].reshape(shape + (len(shape),))
    if len(shape) == 3:
        mid = shape[2] // 2
        values, pos = values[:, :, mid], pos[:, :, mid]
    return float(t_w[windows == w][0]), pos[:, 0, 0], pos[0, :, 1], values


def regime_points(infos: Sequence[RunInfo]) -> list[tuple[float, float, str]]:
    """(St, r, label) of each run in the Courrech du Pont (St, r) plane (dry runs in air)."""
    points = []
    for info in infos:
        eta = info.viscosity if info.viscosity > 0 else AIR_VISCOSITY
        rho_f = info.fluid_density if info.viscosity > 0 else AIR_DENSITY
        st = float(rheology.courrech_stokes_number(info.particle_density, rho_f, info.diameter,
                                                   eta))
        r = float(rheology.density_ratio_r(info.particle_density, rho_f))
        points.append((st, r, info.name + (" (air)" if info.viscosity == 0 else "")))
    return points


def make_figures(out_dir: str | Path, infos: Sequence[RunInfo], samples: RVEData,
                 shapes: Sequence[tuple[int, ...]], comparison: LawComparison | None,
                 field_time: float = PAPER_FIELD_TIME) -> list[Path]:
    """Write the paper's figures as PNGs into `out_dir`; returns their paths."""
    out = Path(out_dir)
    names = {k: info.label for k, info in enumerate(infos)}
    s = samples.selected_only()
    paths: list[Path] = []
    fits = comparison.fits if comparison else {}

    def law_fn(name: str, column: str):
        if name not in fits:
            return None
        law = {"mu(I)": fit.mu_i_law(), "mu(I_v)": fit.mu_iv_law(),
               MU_IV_VISCOUS: fit.mu_iv_law(), "mu_T(G_T)": fit.mu_t_law()}[name]
        params = {k: jnp.asarray(v) for k, v in fits[name].params.items()}
        return lambda x: law.predict(params, jnp.asarray(x))

    # Fig. 4: mu-I (all runs) and mu-I_v (immersed runs: I_v = 0 when dry).
    # mu(I_v) drawn as fitted where it applies (viscous regime) when there were samples.
    iv_law = MU_IV_VISCOUS if MU_IV_VISCOUS in fits else "mu(I_v)"
    for column, xlabel, law, tag in (("inertial", "$I$", "mu(I)", "fig4a_mu_I"),
                                     ("viscous", "$I_v$", iv_law, "fig4b_mu_Iv")):
        x = getattr(s, column)
        ok = _finite_positive(x, s.friction)
        if ok.any():
            paths.append(plots.plot_friction_against(
                x[ok], s.friction[ok], s.run[ok], names, xlabel, out / f"{tag}.png",
                law=law_fn(law, column)))
    # Fig. 5a: mu-G.
    ok = _finite_positive(s.g, s.friction)
    if ok.any():
        paths.append(plots.plot_friction_against(s.g[ok], s.friction[ok], s.run[ok], names,
                                                 r"$\mathcal{G}$", out / "fig5a_mu_G.png"))
    # Fig. 5b: kinetic effects against I, dry and 1 g/(cm s) (whichever exist).
    keep = [k for k, i in enumerate(infos)
            if i.viscosity == 0 or math.isclose(i.viscosity, FIG5B_VISCOSITY)]
    sel = np.isin(s.run, keep) & (s.pressure_total > 0) & (s.shear_stress_total > 0)
    sel &= s.inertial > 0
    if sel.any():
        p_eff = (s.pressure_total - s.pressure) / s.pressure_total
        t_eff = (s.shear_stress_total - s.shear_stress) / s.shear_stress_total
        paths.append(plots.plot_kinetic_effects(s.inertial[sel], p_eff[sel], t_eff[sel],
                                                s.run[sel], names,
                                                out / "fig5b_kinetic_effects.png"))
    # Fig. 5c: mu_T-G_T with the fitted law and the paper's.
    ok = _finite_positive(s.g_total, s.friction_total)
    if ok.any():
        paper = lambda x: rheology.mu_t_of_g(x, **PAPER_MU_T)  # noqa: E731
        fitted = law_fn("mu_T(G_T)", "g_total")
        paths.append(plots.plot_friction_law(
            s.g_total[ok], s.friction_total[ok], s.run[ok], names, fitted or paper,
            r"$\mathcal{G}_T$", out / "fig5c_muT_GT.png",
            reference_law=paper if fitted else None))
    # Fig. 6: B and C against ST and St_M (analytic).
    paths.append(plots.plot_b_and_c(out / "fig6_B_C.png"))
    # Fig. 3: the runs in the (St, r) regime map.
    paths.append(plots.plot_regime_map(regime_points(infos), out / "fig3_regime_map.png"))
    # Fig. 2c,d: mu and T fields at 0.3 s, every 2D run.
    for k, (info, shape) in enumerate(zip(infos, shapes, strict=True)):
        for name, label, levels, tag in (
                ("friction", r"$\mu$", (0.4, 0.6), "fig2c_mu_field"),
                ("granular_temperature", r"$T$ [m$^2$/s$^2$]", None, "fig2d_T_field")):
            t, x, y, values = field_at(samples, k, shape, field_time, name)
            if np.isfinite(values).any():
                paths.append(plots.plot_field(
                    x, y, values, f"{label}, {info.name}, t = {t:.2f} s",
                    out / f"{tag}_{info.name}.png",
                    levels=levels if np.isfinite(values).sum() > 4 else None))
    # Fig. 7: settling curves at the median RVE pressure, for the runs' viscosities.
    etas = sorted({i.viscosity for i in infos if i.viscosity > 0}) or list(PAPER_VISCOSITIES[1:])
    p_med = float(np.median(s.pressure)) if len(s) else 100.0
    paths.append(plots.plot_settling_curves(p_med, infos[0].diameter,
                                            infos[0].particle_density, etas,
                                            out / "fig7_settling.png"))
    return paths


# ---------------------------------------------------------------- everything


def write_report(paths: Sequence[str | Path], out_dir: str | Path, spacing: float = 0.01,
                 window: int = 1, field_time: float = PAPER_FIELD_TIME,
                 spec: cg.CoarseGrainSpec | None = None, iterations: int = 300,
                 log=print) -> dict[str, object]:
    """Analyse the runs and write figures, fits (markdown + CSV) and the per-RVE HDF5 into
    `out_dir`. Returns {'infos', 'samples', 'comparison', 'figures', 'files'}."""
    if not paths:
        raise ConfigError("no results files given")
    if not (math.isfinite(spacing) and spacing > 0):
        raise ConfigError(f"--spacing = {spacing:g} is out of range: must be > 0 [m] (RVE side)")
    if window < 1:
        raise ConfigError(f"--window = {window} is out of range: must be >= 1 (frames per "
                          "sample)")
    if not (math.isfinite(field_time) and field_time >= 0):
        raise ConfigError(f"--field-time = {field_time:g} is out of range: must be >= 0 [s]")
    out = Path(out_dir)
    infos, samples, shapes = analyse_runs(paths, spec=spec, spacing=spacing, window=window)
    for k, info in enumerate(infos):
        rows = samples.run == k
        log(f"granjax: {info.path}: eta_f = {info.viscosity:g} Pa s, "
            f"{int(np.sum(samples.selected[rows]))} of {int(np.sum(rows))} RVE samples "
            "pass the filter")
    files = [write_samples_h5(out / "rve_samples.h5", samples, infos, shapes, spacing)]
    comparison = None
    try:
        comparison = compare_laws(samples, iterations=iterations)
    except ConfigError as err:
        log(f"granjax: no fits: {err}")
    if comparison is not None:
        md = out / "fits.md"
        io.atomic_write_text(md, fits_markdown(comparison, infos))
        files += [md, write_fits_csv(out / "fits.csv", comparison, infos)]
    figures = make_figures(out, infos, samples, shapes, comparison, field_time)
    return {"infos": infos, "samples": samples, "comparison": comparison,
            "figures": figures, "files": files}
