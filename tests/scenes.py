"""Small scene documents shared by the tests (TOML text, as a user would write it)."""


def cavity_toml(*, cells: int = 16, duration: float = 0.5, frames: int = 4,
                run_extra: str = "") -> str:
    """A lid-driven cavity 1 cm square on `cells`^2 nodes (water, lattice velocity 0.05):
    the cheapest scene that goes through the whole `granjax run` driver."""
    extra = f"{run_extra}\n" if run_extra else ""
    return f"""
[scene]
kind = "fluid"
name = "cavity"
flow = "lid_cavity"
[fluid]
viscosity = 1.0e-3
lattice_velocity = 0.05
[domain]
size = [0.01, 0.01]
cells = {cells}
[flow]
lid_velocity = 0.01
[run]
duration = {duration:g}
frames = {frames}
{extra}"""


def collapse_toml(kind: str, cache, *, name: str, dtype: str = "float32",
                  column_height: float = 0.02, packing_seed: int = 3,
                  run: tuple[float, int] | None = None) -> str:
    """A 1.5 cm wide 2D column of the paper's beads in a 6 x 4 cm tank (`kind` dry_collapse
    or immersed_collapse; the caller appends the [fluid] table), packings cached in `cache`:
    a few discs, the cheapest collapse that goes through the real scene builder. `run` =
    (duration [s], frames) adds a [run] table."""
    run_table = "" if run is None else f"[run]\nduration = {run[0]:g}\nframes = {run[1]}\n"
    return f"""
[scene]
kind = "{kind}"
name = "{name}"
dimension = 2
dtype = "{dtype}"
[tank]
length = 0.06
height = 0.04
[column]
length = 0.015
height = {column_height:g}
packing_seed = {packing_seed}
packing_cache = "{cache}"
[particles]
radius = 2.45e-3
radius_spread = 4.0e-5
density = 1180.0
[contact]
normal_stiffness = 6.0e5
restitution = 0.6
friction = 0.34
{run_table}"""
