"""Time grid and normalised Gaussian basis (cpi2_ros.core.basis)."""

import numpy as np
import pytest

from cpi2_ros.core.basis import make_basis


@pytest.mark.parametrize(
    "n_steps,dt,n_basis,width",
    [
        (250, 0.002, 10, 0.5),
        (50, 0.01, 10, 0.5),
        (250, 0.002, 10, 2.0),
        (250, 0.002, 2, 0.5),
        (1000, 0.0005, 25, 0.1),
        (7, 0.1, 3, 0.05),
        (250, 0.002, 40, 0.02),
    ],
)
def test_rows_of_h_sum_to_one(n_steps, dt, n_basis, width):
    """Every row of h is a partition of unity, also with very narrow Gaussians (tail underflow)."""
    b = make_basis(n_steps, dt, n_basis, width)
    assert b.h.shape == b.psi.shape == (n_steps, n_basis)
    assert b.t.shape == (n_steps,)
    assert np.all(np.isfinite(b.h)) and np.all(b.h >= 0)
    np.testing.assert_allclose(b.h.sum(axis=1), 1.0, rtol=0, atol=1e-12)


def test_grid_and_counts():
    """t_i = i dt for i = 0..N-1 and the properties report N and P."""
    b = make_basis(250, 0.002, 10, 0.5)
    np.testing.assert_allclose(b.t, 0.002 * np.arange(250), rtol=0, atol=1e-15)
    assert b.t[0] == 0.0 and b.t[-1] < 0.5
    assert b.n_steps == 250 and b.n_basis == 10


@pytest.mark.parametrize("n_basis,width", [(10, 0.5), (6, 1.0), (11, 0.3)])
def test_psi_peaks_at_centres(n_basis, width):
    """psi_j reaches 1 at its centre (centres equally spaced on [0, T]) and is maximal there."""
    # dt chosen so that every centre j*T/(P-1) falls on the grid; T = n_steps*dt = 1.0
    P = n_basis
    n_steps = 100 * (P - 1)
    dt = 1.0 / n_steps
    b = make_basis(n_steps, dt, P, width)
    centres = np.linspace(0.0, 1.0, P)
    for j, c in enumerate(centres[:-1]):  # the last centre (t = T) is one step past the grid
        i = int(round(c / dt))
        assert b.psi[i, j] == pytest.approx(1.0, abs=1e-12)
        assert np.argmax(b.psi[:, j]) == i
    # the last Gaussian peaks at the last grid step, just below 1
    sigma = width / (P - 1)
    assert b.psi[-1, -1] == pytest.approx(np.exp(-0.5 * (dt / sigma) ** 2), rel=1e-12)
    assert np.all(b.psi <= 1.0)


def test_width_is_fraction_of_spacing():
    """Psi at one spacing from a centre equals exp(-1/(2 width^2)), independent of dt."""
    for dt, n in [(0.002, 250), (0.01, 50)]:
        b = make_basis(n, dt, 11, 0.5)  # spacing 0.05 s, exactly on both grids
        i = int(round(0.05 / dt))
        assert b.psi[i, 0] == pytest.approx(np.exp(-0.5 / 0.25), rel=1e-9)


@pytest.mark.parametrize("B,P,C", [(1, 10, 2), (5, 10, 3), (3, 2, 1), (2, 25, 6), (4, 3, 9)])
def test_basis_sum_adds_in_basis_order_bit_for_bit(B, P, C):
    """basis_sum equals sum_j h[:, j] a[:, j] added in j order from the first, bit for bit."""
    from cpi2_ros.core.kernels import basis_sum

    rng = np.random.default_rng(B * 100 + P * 10 + C)
    h = make_basis(250, 0.002, P, 0.5).h
    a = rng.normal(size=(B, C, P)).swapaxes(1, 2) * 10.0 ** rng.integers(-3, 4, size=(B, P, C))
    want = h[None, :, 0, None] * a[:, None, 0, :]
    for j in range(1, P):
        want = want + h[None, :, j, None] * a[:, None, j, :]
    got = basis_sum(h, a)
    assert got.shape == (B, 250, C) and got.flags.c_contiguous
    assert got.tobytes() == want.tobytes()
    if C >= 2:
        assert got.tobytes() == np.einsum("np,bpc->bnc", h, a).tobytes()
