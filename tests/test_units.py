"""Physical <-> lattice units: the conversions of Krueger et al. 2017, ch. 7, and the
stability checks (tau > 1/2, Mach <= 0.3 with a warning above 0.1)."""

import math

import pytest

from granjax import units
from granjax.config import ConfigError


def test_tau_scaling_reproduces_the_viscosity_and_round_trips():
    dx, nu, rho0 = 1e-3, 1e-6, 1000.0
    lu = units.units_from_tau(dx, nu, 0.8, rho0)
    assert math.isclose(lu.kinematic_viscosity(nu), (0.8 - 0.5) / 3.0, rel_tol=1e-12)
    assert math.isclose(lu.velocity_to_si(lu.velocity(0.37)), 0.37, rel_tol=1e-12)
    # A force density F [N/m^3] accelerates the fluid at F / rho0: both conversions agree.
    assert math.isclose(lu.force_density(9.81 * rho0), lu.acceleration(9.81), rel_tol=1e-12)
    assert math.isclose(units.dx_from_diameter(4.9e-3, 10), 4.9e-4)


def test_velocity_scaling_sets_mach_and_report():
    lu = units.units_from_lattice_velocity(1e-3, 0.1, 0.05, 1000.0)
    report = units.check_units(lu, 1e-6, 0.1, 0.1)
    assert math.isclose(report.mach, 0.05 * math.sqrt(3.0), rel_tol=1e-12)
    assert math.isclose(report.tau, report.lattice_viscosity * 3.0 + 0.5, rel_tol=1e-12)
    assert math.isclose(report.grid_reynolds, 0.05 / report.lattice_viscosity, rel_tol=1e-12)
    assert math.isclose(report.reynolds, 1e4, rel_tol=1e-12)
    assert set(report.as_text()) >= {"tau", "lattice viscosity [lu]", "Mach number",
                                     "grid Reynolds number", "sound speed [m/s]"}
    # the lattice's sound speed: the velocity scale over the Mach number
    assert math.isclose(report.sound_speed, 0.1 / report.mach, rel_tol=1e-12)


def test_tau_at_or_below_one_half_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"\[fluid\]\.tau = 0\.5 .*> 0\.5") as err:
        units.units_from_tau(1e-3, 1e-6, 0.5, 1000.0, field="[fluid].tau")
    assert "\n" not in str(err.value)


def test_mach_warns_above_0_1_and_is_refused_above_0_3():
    lu = units.units_from_lattice_velocity(1e-3, 1.0, 0.1, 1000.0)  # Ma = 0.173
    with pytest.warns(units.MachWarning, match="lid_velocity"):
        units.check_units(lu, 1e-6, 1.0, 0.1, velocity_field="[flow].lid_velocity")
    lu = units.units_from_lattice_velocity(1e-3, 1.0, 0.2, 1000.0)  # Ma = 0.346
    with pytest.raises(ConfigError, match=r"\[flow\]\.lid_velocity: Mach number 0\.346"):
        units.check_units(lu, 1e-6, 1.0, 0.1, velocity_field="[flow].lid_velocity")
