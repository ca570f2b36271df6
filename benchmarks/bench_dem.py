"""DEM throughput: particle-steps per second of the dry collapse, beside LIGGGHTS.

Scenes (float32, the configs' contact law: Hookean spring-dashpot, tangential spring with
history and Coulomb friction mu_p = 0.34, e = 0.6, dt = t_c / 20):

- 2D: `configs/dry_collapse.toml`, the paper's A = 1.73 column, about 250 discs;
- 3D: `configs/dry_collapse_3d.toml`, the same column 6.5 cm deep, about 3,600 spheres
  (`--quick`: a 4 cm tall column of about 1,400).

Each is timed from the released column (gate removed at t = 0) as a jitted chunk of steps,
single scene and as a `jax.vmap` batch of 8 scenes with friction 0.2 ... 0.5, medians over
repeats after a warm-up (compile) run. LIGGGHTS 3.8 (`apt-get install liggghts`, never a
run-time dependency) runs the same 3D scene in the same benchmark run: the very same grains
(granjax's packing written as a LIGGGHTS data file), `hooke/stiffness` with `tangential
history`, k_n, k_t = 2/7 k_n, gamma_n from e, no tangential dashpot, the same dt, the tank's
floor and walls as `wall/gran` planes, 1 process; its "Loop time" is the figure.

Differences that remain: LIGGGHTS takes one absolute gamma_n (from the mean pair mass)
where granjax sets it per pair from that pair's m_eff (radii differ by +- 1.6 %), and
LIGGGHTS uses a half-list with Newton's third law where granjax's Dense list evaluates each
pair from both sides.

    .venv/bin/python benchmarks/bench_dem.py [--quick] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import ROOT, median_time  # noqa: E402

from granjax.config import Document, load_toml  # noqa: E402
from granjax.dem import damping_coefficient  # noqa: E402
from granjax.models import collapse  # noqa: E402
from granjax.run.simulate import scan_steps  # noqa: E402

DECKS = Path(__file__).resolve().parent / "liggghts"
BATCH_FRICTION = (0.2, 0.24, 0.28, 0.32, 0.36, 0.4, 0.45, 0.5)


def load_scene(config: str, quick_height: float | None = None) -> collapse.CollapseScene:
    data = load_toml(ROOT / config)
    data["column"]["packing_cache"] = str(ROOT / "out" / "packings")
    if quick_height is not None:
        data["column"]["height"] = quick_height
    cfg, params = collapse.read_collapse_config(Document(data, config))
    return collapse.build_scene(cfg, params)


def time_granjax(scene: collapse.CollapseScene, n_steps: int, repeats: int,
                 batch: int | None) -> float:
    """Median particle-steps/s of `n_steps` from the released column (batch: x batch)."""
    step = scene.step
    if batch is None:
        fn = jax.jit(lambda p, s: scan_steps(step, p, s, n_steps))
        args = (scene.params, scene.state)
        count = 1
    else:
        params = dataclasses.replace(
            scene.params, friction=jnp.asarray(BATCH_FRICTION[:batch],
                                               scene.params.friction.dtype))
        axes = jax.tree_util.tree_map(lambda _: None, scene.params)
        axes = dataclasses.replace(axes, friction=0)
        states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * batch), scene.state)
        fn = jax.jit(jax.vmap(lambda p, s: scan_steps(step, p, s, n_steps),
                              in_axes=(axes, 0)))
        args = (params, states)
        count = batch
    seconds = median_time(fn, *args, repeats=repeats)
    return count * scene.packing.count * n_steps / seconds


def liggghts_binary() -> str | None:
    for name in ("liggghts", "lmp_auto", "lmp"):
        path = shutil.which(name)
        if path:
            return path
    return None


def write_liggghts_data(scene: collapse.CollapseScene, path: Path) -> None:
    """The packing as an atom_style granular data file (id type diameter density x y z).

    granjax's y is vertical; the LIGGGHTS deck has gravity along -z, so (x, y, z) ->
    (x, z, y): depth becomes LIGGGHTS' y.
    """
    cfg = scene.config
    length, height, depth = cfg.tank
    pos, radius = scene.packing.position, scene.packing.radius
    lines = ["granjax packing for LIGGGHTS", "", f"{len(radius)} atoms", "1 atom types", "",
             f"0.0 {length} xlo xhi", f"0.0 {depth} ylo yhi", f"0.0 {height} zlo zhi", "",
             "Atoms", ""]
    for k, (p, r) in enumerate(zip(pos, radius, strict=True)):
        lines.append(f"{k + 1} 1 {2 * r:.10e} {cfg.density:.6f} {p[0]:.10e} {p[2]:.10e} "
                     f"{p[1]:.10e}")
    path.write_text("\n".join(lines) + "\n")


class LiggghtsRunner:
    """One LIGGGHTS run of the same grains, law, dt and walls per call, returning its
    particle-steps per second (the deck's loop time: contacts and integration only); the
    data file is written once. None from `make` where LIGGGHTS is not installed."""

    def __init__(self, binary: str, scene: collapse.CollapseScene, n_steps: int):
        p = scene.params
        k_n = float(p.normal_stiffness)
        mean_mass = float(np.mean(np.asarray(scene.state.mass)))
        gamma_n = float(damping_coefficient(float(p.restitution), k_n, 0.5 * mean_mass))
        self._tmp = tempfile.TemporaryDirectory()
        data = Path(self._tmp.name) / "column.data"
        write_liggghts_data(scene, data)
        self._command = [
            binary, "-in", str(DECKS / "in.collapse"), "-log", "none", "-echo", "none",
            "-var", "data", str(data), "-var", "nsteps", str(n_steps),
            "-var", "kn", f"{k_n:.10g}",
            "-var", "kt", f"{float(p.stiffness_ratio) * k_n:.10g}",
            "-var", "gn", f"{gamma_n:.10g}", "-var", "mu", f"{float(p.friction):.10g}",
            "-var", "dt", f"{scene.static.dt:.10g}"]

    @classmethod
    def make(cls, scene: collapse.CollapseScene, n_steps: int) -> LiggghtsRunner | None:
        binary = liggghts_binary()
        return None if binary is None else cls(binary, scene, n_steps)

    def __call__(self) -> float:
        out = subprocess.run(self._command, cwd=self._tmp.name, capture_output=True,
                             text=True, check=False, env=dict(os.environ, OMP_NUM_THREADS="1"))
        match = re.search(r"Loop time of ([0-9.eE+-]+) on 1 procs for (\d+) steps with "
                          r"(\d+) atoms", out.stdout)
        if match is None:
            raise RuntimeError("LIGGGHTS failed:\n" + out.stdout[-2000:] + out.stderr)
        seconds, steps, atoms = float(match[1]), int(match[2]), int(match[3])
        return atoms * steps / seconds

    def close(self) -> None:
        self._tmp.cleanup()


def time_liggghts(scene: collapse.CollapseScene, n_steps: int, repeats: int) -> float | None:
    """Median LIGGGHTS particle-steps/s for the same grains, law, dt and walls."""
    runner = LiggghtsRunner.make(scene, n_steps)
    if runner is None:
        return None
    try:
        rates = [runner() for _ in range(repeats + 1)]  # the first run warms the file cache
    finally:
        runner.close()
    return float(np.median(rates[1:]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs, smaller 3D column")
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    steps_2d, steps_3d = (500, 100) if args.quick else (2000, 500)
    load = os.getloadavg()[0]
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores, "
          f"load average {load:.2f} at start; medians of {repeats} run(s) after warm-up")

    scene_2d = load_scene("configs/dry_collapse.toml")
    scene_3d = load_scene("configs/dry_collapse_3d.toml", 0.04 if args.quick else None)
    rows = []
    for label, scene, n in (("2D collapse", scene_2d, steps_2d),
                            ("3D collapse", scene_3d, steps_3d)):
        single = time_granjax(scene, n, repeats, None)
        batch = time_granjax(scene, n, repeats, len(BATCH_FRICTION))
        rows.append((label, scene.packing.count, n, scene.static.dt, single, batch))
    ligg = time_liggghts(scene_3d, steps_3d * 4, repeats)

    print(f"\n{'scene':14s} {'particles':>9s} {'steps':>6s} {'dt [s]':>9s} "
          f"{'granjax single':>15s} {'granjax vmap x8':>16s} {'LIGGGHTS 1 proc':>16s}")
    for label, n_part, n, dt, single, batch in rows:
        lg = f"{ligg / 1e6:13.2f} M" if (ligg and label.startswith("3D")) else "-".rjust(15)
        print(f"{label:14s} {n_part:9d} {n:6d} {dt:9.2e} {single / 1e6:13.2f} M "
              f"{batch / 1e6:14.2f} M {lg}")
    if ligg:
        _, _, _, _, single, batch = rows[1]
        print(f"\n3D ratios to LIGGGHTS (targets: single >= 0.5, batch >= 1.0): single "
              f"{single / ligg:.2f}, batch {batch / ligg:.2f}")
    else:
        print("\nLIGGGHTS not found (apt-get install liggghts): no peer figure")
    print(f"(particle-steps per second; load average {os.getloadavg()[0]:.2f} at the end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
