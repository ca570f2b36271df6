"""Velocity sets and equilibrium: the moment identities of Krueger et al. 2017, sec. 3.4."""

import jax.numpy as jnp
import numpy as np
import pytest

from granjax.lbm import D2Q9, D3Q19, equilibrium, get_lattice, macroscopic, momentum_flux_neq

LATTICES = [D2Q9, D3Q19]


@pytest.mark.parametrize("lat", LATTICES, ids=lambda lat: lat.name)
def test_lattice_isotropy_up_to_fourth_order(lat):
    """sum w = 1, sum w c c = cs2 I, sum w c^4 = cs2^2 (d_ab d_cd + d_ac d_bd + d_ad d_bc)."""
    c, w, eye = lat.c.astype(float), lat.w, np.eye(lat.d)
    assert np.isclose(w.sum(), 1.0, atol=1e-15)
    assert np.allclose(np.einsum("i,ia->a", w, c), 0.0, atol=1e-15)
    assert np.allclose(np.einsum("i,ia,ib->ab", w, c, c), lat.cs2 * eye, atol=1e-15)
    assert np.allclose(np.einsum("i,ia,ib,ic->abc", w, c, c, c), 0.0, atol=1e-15)
    fourth = np.einsum("i,ia,ib,ic,id->abcd", w, c, c, c, c)
    iso = lat.cs2 ** 2 * (np.einsum("ab,cd->abcd", eye, eye) + np.einsum("ac,bd->abcd", eye, eye)
                          + np.einsum("ad,bc->abcd", eye, eye))
    assert np.allclose(fourth, iso, atol=1e-15)
    assert (lat.c[lat.opp] == -lat.c).all() and (lat.c[0] == 0).all()
    assert get_lattice(lat.name.lower()) is lat


def test_unknown_lattice_is_refused_with_the_known_names():
    with pytest.raises(KeyError, match="D2Q9"):
        get_lattice("D3Q27")


@pytest.mark.parametrize("lat", LATTICES, ids=lambda lat: lat.name)
def test_equilibrium_moments_are_euler(lat):
    """f^eq has density rho, momentum rho u and flux rho cs2 I + rho u u (exact for any u)."""
    rng = np.random.default_rng(1)
    grid = (3,) * lat.d
    rho = jnp.asarray(1.0 + 0.1 * rng.standard_normal(grid), jnp.float64)
    u = jnp.asarray(0.05 * rng.standard_normal((lat.d, *grid)), jnp.float64)
    feq = equilibrium(lat, rho, u)
    r, v = macroscopic(lat, feq)
    assert np.allclose(r, rho, atol=1e-14) and np.allclose(v, u, atol=1e-14)
    # The non-equilibrium flux against the Euler flux written as an equilibrium of zero...
    pi = momentum_flux_neq(lat, feq, jnp.zeros_like(feq))
    k = 0
    for a in range(lat.d):
        for b in range(a, lat.d):
            expect = rho * u[a] * u[b] + (lat.cs2 * rho if a == b else 0.0)
            assert np.allclose(pi[k], expect, atol=1e-14)
            k += 1
    # ...and zero-centred storage is the same equilibrium minus the weights.
    shifted = equilibrium(lat, rho, u, zero_centred=True)
    w = lat.w.reshape((-1,) + (1,) * lat.d)
    assert np.allclose(shifted + w, feq, atol=1e-15)
    r0, v0 = macroscopic(lat, shifted, zero_centred=True)
    assert np.allclose(r0, rho, atol=1e-14) and np.allclose(v0, u, atol=1e-14)


@pytest.mark.parametrize("lat", [D2Q9, D3Q19], ids=lambda lat: lat.name)
def test_zero_filled_streaming_along_walled_axes_equals_periodic_streaming(lat):
    """Along an axis that ends in wall layers, streaming may fill with zeros instead of
    wrapping (granjax.lbm.stream): after bounce-back the populations are identical, bit for
    bit, in every cell. The box is walled on every axis but the last, which stays periodic."""
    from granjax.lbm.boundary import bounce_back, make_bounce_back
    from granjax.lbm.stream import closed_axes, stream

    grid = (9, 7) if lat.d == 2 else (7, 6, 5)
    solid = np.zeros(grid, bool)
    for axis in range(lat.d - 1):
        index = [slice(None)] * lat.d
        for end in (0, -1):
            index[axis] = end
            solid[tuple(index)] = True
    closed = closed_axes(solid)
    assert closed == (True,) * (lat.d - 1) + (False,)
    walls = make_bounce_back(lat, solid)
    f = jnp.asarray(np.random.default_rng(0).standard_normal((lat.q, *grid)))
    periodic = bounce_back(lat, walls, f, stream(lat, f), zero_centred=True)
    filled = bounce_back(lat, walls, f, stream(lat, f, closed), zero_centred=True)
    np.testing.assert_array_equal(np.asarray(filled), np.asarray(periodic))
