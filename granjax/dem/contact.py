"""The contact law: linear spring-dashpot in the normal direction, a tangential spring with
history capped by Coulomb friction, and an optional rolling spring, for any pair of bodies.

Normal (Cundall & Strack 1979; Luding 2008, Sec. 2.2). With overlap delta >= 0 and approach
rate d(delta)/dt, the normal force magnitude is f_n = k_n delta + gamma_n d(delta)/dt. The
dashpot is set from the restitution coefficient e through the analytic solution of the damped
oscillator (Luding 2008, Eqs. 4-6), with m_eff = m_i m_j / (m_i + m_j) (m_eff = m_i for a wall):

    gamma_n = 2 sqrt(k_n m_eff) (-ln e) / sqrt(pi^2 + ln^2 e),
    t_c     = pi / sqrt(k_n / m_eff - (gamma_n / (2 m_eff))^2),   e = exp(-gamma_n t_c / (2 m_eff)).

The contact lasts while delta > 0; near the end the dashpot pulls (f_n < 0), which is what
makes the relation exact (the measured restitution of a binary collision equals e).

Tangential (Cundall & Strack 1979; Luding 2008, Sec. 2.3). The spring elongation xi is contact
history. Each step it is first carried into the current tangent plane (its normal component is
removed and its length restored, Luding 2008 Eq. 13), then grown by v_t dt, with v_t the
tangential relative velocity of the contact point including the rotation of both bodies. The
trial force f_t = -k_t xi - gamma_t v_t is capped by mu max(f_n, 0); on slip the force is put
on the cap and the spring truncated to xi = -(f_t + gamma_t v_t) / k_t (Luding 2008 Eq. 14),
so it stays consistent with the force it carries. The cap uses the compressive part of f_n:
the tensile dashpot pull at the end of a contact is a model artefact that should not generate
friction (it changes the friction impulse of an e = 0.9 impact by 0.1 %).

Rolling (Luding 2008, Sec. 2.4), optional. A second spring driven by the rolling velocity
v_r = a' (omega_i - omega_j) x n, with a' = a_i a_j / (a_i + a_j), capped by mu_r max(f_n, 0)
and acting as the torque a' n x f_r on body i. Rigid co-rotation of both bodies gives no
rolling velocity, so the model is objective.

Differentiability: the law is written with `where` and safe norms (no sqrt of zero on any
branch, masked or not), so `jax.grad` stays finite at contact onset, at the Coulomb cap and
for padded neighbour slots.

Sign conventions: `normal` is the unit vector from the body to its partner; forces and torques
returned act on the body. The partner receives -force and the torque (a_j n) x force minus
the rolling torque.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from granjax.dem.particles import cross, omega_cross

Array = jax.Array


def damping_coefficient(restitution: Array, stiffness: Array, effective_mass: Array) -> Array:
    """Normal dashpot gamma_n [kg/s] giving restitution e for a linear spring k_n [N/m]."""
    log_e = jnp.log(restitution)
    return 2.0 * jnp.sqrt(stiffness * effective_mass) * (-log_e) / jnp.sqrt(math.pi**2 + log_e**2)


def contact_duration(stiffness: Array, restitution: Array, effective_mass: Array) -> Array:
    """Duration t_c [s] of a linear spring-dashpot contact (Luding 2008, Eq. 5).

    pi / sqrt(k/m - (gamma/2m)^2) with the gamma above simplifies to sqrt(m/k (pi^2 + ln^2 e)).
    """
    return jnp.sqrt(effective_mass / stiffness * (math.pi**2 + jnp.log(restitution) ** 2))


def _dot(a: Array, b: Array) -> Array:
    """a . b over the last (D = 2 or 3) axis, keeping it. Written out by component so that XLA
    fuses it with the surrounding elementwise work instead of emitting a reduction."""
    out = a[..., :1] * b[..., :1]
    for k in range(1, a.shape[-1]):
        out = out + a[..., k:k + 1] * b[..., k:k + 1]
    return out


def _smallest_square(square: Array) -> Array:
    """The smallest squared length (or force) whose inverse square is still finite.

    Rescaling by old_sq / new_sq or by rsqrt(|F|^2) has derivatives ~ 1 / new_sq^2 and
    |F|^-3, which overflow a float32 below new_sq ~ 1e-19 (and inf times a zero cotangent is
    NaN, so masking the result does not help). Squares under this bound (lengths < 3e-10 m
    or forces < 3e-10 N in float32, 1e-77 in float64) are treated as zero.
    """
    return jnp.sqrt(jnp.finfo(square.dtype).tiny)


def _carry_into_plane(spring: Array, normal: Array) -> Array:
    """Remove the normal part of a spring and restore its length (Luding 2008, Eq. 13)."""
    projected = spring - _dot(spring, normal) * normal
    old_sq = _dot(spring, spring)
    new_sq = _dot(projected, projected)
    ok = new_sq > _smallest_square(new_sq)     # shorter springs are left unrescaled
    ratio = jnp.where(ok, old_sq / jnp.where(ok, new_sq, 1.0), 1.0)
    return projected * jnp.sqrt(ratio)


def _coulomb_cap(force: Array, cap: Array) -> tuple[Array, Array]:
    """Scale `force` onto |force| <= cap; returns (capped force, slipping mask)."""
    force_sq = _dot(force, force)
    slip = force_sq > jnp.maximum(cap**2, _smallest_square(force_sq))
    scale = cap * jax.lax.rsqrt(jnp.where(slip, force_sq, 1.0))
    return jnp.where(slip, force * scale, force), slip


class ContactResult(NamedTuple):
    """Force [N] and torque [N m] on the body, the updated springs [m], and the rolling part
    of the torque (None without rolling), which the partner receives with opposite sign."""

    force: Array
    torque: Array
    spring: Array
    rolling_spring: Array | None
    rolling_torque: Array | None


def contact_law(*, normal: Array, overlap: Array, touching: Array, effective_mass: Array,
                arm: Array, rolling_radius: Array, velocity: Array, angular_velocity: Array,
                spring: Array, rolling_spring: Array | None, normal_stiffness: Array,
                restitution: Array, stiffness_ratio: Array, tangential_damping_ratio: Array,
                friction: Array, rolling_friction: Array | None = None,
                rolling_damping_ratio: Array | None = None, dt: float) -> ContactResult:
    """Evaluate one contact (any batch shape `...`).

    Args:
      normal: (..., D) unit vector from the body to its partner.
      overlap: (...) delta [m]; only `touching` contacts produce force.
      touching: (...) bool, delta > 0 on a real pair.
      effective_mass: (...) m_eff [kg].
      arm: (...) distance from the body's centre to the contact point [m].
      rolling_radius: (...) a' [m] (ignored without a rolling spring).
      velocity: (..., D) velocity of the body's material point at the contact minus the
        partner's [m/s] (includes both rotations).
      angular_velocity: (..., A) omega_body - omega_partner [1/s] (rolling only).
      spring, rolling_spring: (..., D) history [m]; `rolling_spring=None` disables rolling.
      restitution, friction: scalars, or (...) per contact (pairs and walls evaluated in one
        call); the other parameters are scalars.
      dt: time step [s] by which the springs grow; 0 evaluates the force without growth.
    """
    gamma_n = damping_coefficient(restitution, normal_stiffness, effective_mass)[..., None]
    approach = _dot(velocity, normal)
    delta = overlap[..., None]
    if dt > 0.0:
        # In the step where a contact begins or ends only the time spent in contact,
        # ~ delta / |d(delta)/dt|, carries the dashpots, so their impulse is right and the force
        # is continuous in delta: otherwise gamma v_n switches on in a jump whose timing no
        # gradient sees (Zhong et al. 2023). Sustained contacts (|d delta| < delta) get weight 1.
        travel = jnp.abs(approach) * dt
        partial = (travel > delta) & (delta > 0.0)
        weight = jnp.where(partial, delta / jnp.where(partial, travel, 1.0), 1.0)
        gamma_n = gamma_n * weight
    f_n = normal_stiffness * delta + gamma_n * approach
    compressive = jnp.maximum(f_n, 0.0)
    on = touching[..., None]

    k_t = stiffness_ratio * normal_stiffness
    gamma_t = tangential_damping_ratio * gamma_n  # carries the onset weight too
    v_t = velocity - approach * normal
    xi = _carry_into_plane(spring, normal) + v_t * dt
    trial = -k_t * xi - gamma_t * v_t
    f_t, slip = _coulomb_cap(trial, jnp.asarray(friction)[..., None] * compressive)
    xi = jnp.where(slip, -(f_t + gamma_t * v_t) / k_t, xi)

    force = jnp.where(on, f_t - f_n * normal, 0.0)
    f_t = jnp.where(on, f_t, 0.0)
    torque = cross(arm[..., None] * normal, f_t)
    new_spring = jnp.where(on, xi, 0.0)

    new_rolling = rolling_torque = None
    if rolling_spring is not None:
        a_roll = rolling_radius[..., None]
        v_r = a_roll * omega_cross(angular_velocity, normal)
        gamma_r = rolling_damping_ratio * gamma_n
        xi_r = _carry_into_plane(rolling_spring, normal) + v_r * dt
        trial_r = -k_t * xi_r - gamma_r * v_r
        f_r, slip_r = _coulomb_cap(trial_r, rolling_friction * compressive)
        xi_r = jnp.where(slip_r, -(f_r + gamma_r * v_r) / k_t, xi_r)
        rolling_torque = jnp.where(on, cross(normal, a_roll * f_r), 0.0)
        torque = torque + rolling_torque
        new_rolling = jnp.where(on, xi_r, 0.0)
    return ContactResult(force, torque, new_spring, new_rolling, rolling_torque)
