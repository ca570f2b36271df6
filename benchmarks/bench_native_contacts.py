"""DEM contact forces: the compiled contacts kernel (backend "native") against the pure-JAX
law (backend "xla"), forward and reverse, beside LIGGGHTS, in one run.

Scenes (float32, the configs' contact law):

- `3d`: the paper's 3D dry column, configs/dry_collapse_3d.toml with its shipped packing
  (configs/packings, seed 0: 3,486 spheres, tank 38 x 20 x 6.5 cm, 5 walls, no rolling);
- `2d`: the 2D default job's grains, configs/immersed_water.toml's DEM (about 250 discs,
  rolling resistance on), run dry: the contacts are the same, the fluid is not part of this.

For each scene and backend: particle-steps per second of `--steps` DEM steps from the
released column (one jitted `scan_steps`), and of the gradient of the grains' mean height
after those steps with respect to (k_n, e, mu_p) through them (reverse mode, the step under
`jax.checkpoint` as the inverse driver runs it); medians of `--repeats` after a warm-up
call, the programs of both backends alternating so that a change of load hits both alike.
Then the split of one xla step (`--profile`): the contact forces alone (gathers, law,
segment-sum scatter) against the whole step, to say what the kernel covers. LIGGGHTS
(benchmarks/bench_dem.py's deck and data file, same grains, law, dt and walls, 1 process)
runs the 3D scene in the same run when it is installed, alternating with the native forward
over the same 4 x --steps steps (`--peer-repeats` pairs): the ratio is the median of the
pairs' ratios, with their range.

    .venv/bin/python benchmarks/bench_native_contacts.py [--steps 200] [--repeats 3]
        [--peer-repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import ROOT  # noqa: E402
from bench_dem import LiggghtsRunner  # noqa: E402

from granjax.config import Document, load_toml  # noqa: E402
from granjax.dem.model import (  # noqa: E402
    _all_forces,
    _joint_law,
    _native_forces,
    _pair_inputs,
    _partner_torque,
    _wall_inputs,
    contacts_backend_in_use,
    make_dem,
)
from granjax.models import collapse  # noqa: E402
from granjax.native.contacts import make_contact_forces  # noqa: E402
from granjax.run.scan import scan_steps  # noqa: E402

SCENES = {"3d": ("configs/dry_collapse_3d.toml", "configs/packings"),
          "2d": ("configs/immersed_water.toml", "out/packings")}


def load_scene(name: str) -> collapse.CollapseScene:
    """The dry DEM scene of a config, with its packing (poured once into the cache)."""
    config, cache = SCENES[name]
    data = load_toml(ROOT / config)
    data["scene"]["kind"] = "dry_collapse"
    data.pop("fluid", None)
    data["column"]["packing_cache"] = str(ROOT / cache)
    cfg, params = collapse.read_collapse_config(Document(data, config))
    return collapse.build_scene(cfg, params)


def programs(scene: collapse.CollapseScene, backend: str, steps: int) -> dict:
    """{(what, backend): zero-argument callable} of the forward and the gradient."""
    static = dataclasses.replace(scene.static, backend=backend)
    step = make_dem(static)[1]
    used = contacts_backend_in_use(static)
    forward = jax.jit(lambda p, s: scan_steps(step, p, s, steps))

    def loss(fit, p, s):
        p = dataclasses.replace(p, normal_stiffness=fit[0], restitution=fit[1], friction=fit[2])
        final = scan_steps(jax.checkpoint(step), p, s, steps)
        return jnp.mean(final.position[:, 1])

    grad = jax.jit(jax.grad(loss))
    p, s = scene.params, scene.state
    fit = jnp.stack([p.normal_stiffness, p.restitution, p.friction])
    return {("forward", used): lambda: forward(p, s),
            ("gradient", used): lambda: grad(fit, p, s)}


def _median_call(fn, *args, repeats: int = 30) -> float:
    jax.block_until_ready(fn(*args))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def profile(scene: collapse.CollapseScene) -> dict[str, float]:
    """Median seconds of the xla contact forces' parts at the packing, each jitted alone on
    the previous part's outputs: the gathers and geometry (`_pair_inputs`, `_wall_inputs`),
    the law over pairs and walls (`_joint_law`), the scatter (partner torque, segment sums,
    wall sums); the three together (`_all_forces`), and the native kernel."""
    static, p, s = scene.static, scene.params, scene.state
    args = (s.position, s.velocity, s.angular_velocity, s.time, s.neighbours.idx,
            s.pair_spring, s.pair_rolling)

    def inputs(p, s, x, v, w, t, idx, ps, pr):
        pair_in, _, arm_j = _pair_inputs(p, x, v, w, s.radius, s.mass, idx, ps, pr)
        wall_in, _, _ = _wall_inputs(static, p, x, v, w, s.radius, s.mass, t, s.wall_spring,
                                     s.wall_rolling)
        return pair_in, wall_in, arm_j

    def law(p, pair_in, wall_in):
        return _joint_law(pair_in, wall_in, p, static.dt)

    def scatter(pair, wall, normal, arm_j, idx, n):
        torque_j = _partner_torque(pair, normal, arm_j)
        ends = jnp.concatenate([idx[1], idx[0]])
        force = jax.ops.segment_sum(jnp.concatenate([pair.force, -pair.force]), ends,
                                    n + 1)[:n]
        torque = jax.ops.segment_sum(jnp.concatenate([pair.torque, torque_j]), ends,
                                     n + 1)[:n]
        return force + jnp.sum(wall.force, 1), torque + jnp.sum(wall.torque, 1)

    pair_in, wall_in, arm_j = jax.jit(inputs)(p, s, *args)
    pair, wall = jax.jit(law)(p, pair_in, wall_in)
    n = s.position.shape[0]
    out = {"gathers": _median_call(jax.jit(inputs), p, s, *args),
           "law": _median_call(jax.jit(law), p, pair_in, wall_in),
           "scatter": _median_call(jax.jit(scatter, static_argnums=5), pair, wall,
                                   pair_in["normal"], arm_j, s.neighbours.idx, n),
           "all": _median_call(jax.jit(lambda p, s, *a: _all_forces(static, p, s, *a,
                                                                    static.dt)[:2]),
                               p, s, *args)}
    native = dataclasses.replace(static, backend="native")
    if contacts_backend_in_use(native) == "native":
        kernel = make_contact_forces(static.dim, static.dtype, static.rolling, static.dt)
        out["native"] = _median_call(
            jax.jit(lambda p, s, *a: _native_forces(static, kernel, p, s, *a)[:2]), p, s, *args)
    return out


def alternating_medians(progs: dict, repeats: int) -> dict:
    for fn in progs.values():
        jax.block_until_ready(fn())
    samples = {k: [] for k in progs}
    for _ in range(repeats):
        for key, fn in progs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            samples[key].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in samples.items()}


def peer_ratios(scene: collapse.CollapseScene, steps: int, repeats: int) -> dict | None:
    """The native forward and LIGGGHTS over the same `steps` steps from the release,
    alternating (native, LIGGGHTS) `repeats` times after a warm-up of each, so that a change
    of this shared machine's speed hits both alike: the rates' medians and the median and
    range of the per-pair ratios. None without LIGGGHTS or the native kernels."""
    static = dataclasses.replace(scene.static, backend="native")
    runner = LiggghtsRunner.make(scene, steps)
    if runner is None or contacts_backend_in_use(static) != "native":
        return None
    forward = programs(scene, "native", steps)[("forward", "native")]
    n = scene.packing.count
    try:
        jax.block_until_ready(forward())
        runner()
        native, peer = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(forward())
            native.append(n * steps / (time.perf_counter() - t0))
            peer.append(runner())
    finally:
        runner.close()
    ratios = [a / b for a, b in zip(native, peer, strict=True)]
    return {"native": statistics.median(native), "liggghts": statistics.median(peer),
            "ratio": statistics.median(ratios), "low": min(ratios), "high": max(ratios)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenes", default="3d,2d")
    parser.add_argument("--no-liggghts", action="store_true")
    parser.add_argument("--peer-repeats", type=int, default=5,
                        help="alternating native / LIGGGHTS pairs of 4 x --steps steps")
    parser.add_argument("--profile", action="store_true", help="also split one xla step")
    args = parser.parse_args(argv)
    print(f"jax {jax.__version__}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} at start; {args.steps} steps, medians of {args.repeats}")
    rows = []
    for name in args.scenes.split(","):
        scene = load_scene(name)
        n = scene.packing.count
        if args.profile:
            parts = profile(scene)
            print(f"{name}: contact forces at the packing [ms]: " + ", ".join(
                f"{k} {v * 1e3:.2f}" for k, v in parts.items()), flush=True)
        progs = {}
        for backend in ("xla", "native"):
            progs.update(programs(scene, backend, args.steps))
        measured = alternating_medians(progs, args.repeats)
        rate = {k: n * args.steps / v for k, v in measured.items()}
        ligg = None
        if name == "3d" and not args.no_liggghts:
            ligg = peer_ratios(scene, args.steps * 4, args.peer_repeats)
        rows.append((name, n, scene.static.dt, rate, ligg))
        print(f"{name}: {n} grains, dt {scene.static.dt:.3g} s, rolling "
              f"{scene.static.rolling}", flush=True)

    print("\nparticle-steps per second [M] (gradient: of 3 parameters through the steps)")
    print("| scene | grains | forward xla | forward native | native / xla | gradient xla | "
          "gradient native | native / xla |")
    print("|---|---|---|---|---|---|---|---|")
    for name, n, _, rate, _ in rows:
        fx, fn = rate.get(("forward", "xla")), rate.get(("forward", "native"))
        gx, gn = rate.get(("gradient", "xla")), rate.get(("gradient", "native"))
        if fn is None or gn is None:
            print(f"| {name} | {n} | {fx / 1e6:.3f} | (native not built) | | {gx / 1e6:.3f} "
                  "| | |")
            continue
        print(f"| {name} | {n} | {fx / 1e6:.3f} | {fn / 1e6:.3f} | {fn / fx:.2f}x | "
              f"{gx / 1e6:.3f} | {gn / 1e6:.3f} | {gn / gx:.2f}x |")
    for name, _, _, _, ligg in rows:
        if name != "3d" or args.no_liggghts:
            continue
        if ligg is None:
            print("\nLIGGGHTS or the native kernels missing: no peer figure")
            continue
        print(f"\n{name} native forward against LIGGGHTS 3.8 (1 process), {args.steps * 4} "
              f"steps from the release, {args.peer_repeats} alternating pairs: native "
              f"{ligg['native'] / 1e6:.3f} M, LIGGGHTS {ligg['liggghts'] / 1e6:.3f} M "
              f"(medians); native / LIGGGHTS {ligg['ratio']:.2f} (median of the pairs' "
              f"ratios, range {ligg['low']:.2f}-{ligg['high']:.2f}; target >= 1)")
    print(f"(load average {os.getloadavg()[0]:.2f} at the end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
