"""Stiffness, workspace and design analysis (issue 3)."""

import numpy as np
import pytest
import scipy.linalg
from conftest import random_poses

from analysis.design import design_sweep
from analysis.stiffness import (
    eigen_stiffness,
    global_stiffness_index,
    stiffness_matrix,
    torsional_stiffness_batch,
    workspace_grid,
)
from analysis.workspace import dynamic_feasibility, static_feasibility_batch
from cpppms_ocp import CpppmsModel, ParameterError
from cpppms_ocp.allocation import Allocator


def test_stiffness_matrix_symmetric_psd(model, rng):
    for q in random_poses(rng, 20, h1=(0.4, 0.4)):
        K = stiffness_matrix(model, q)
        np.testing.assert_allclose(K, K.T, atol=1e-9)
        assert np.min(np.linalg.eigvalsh(K)) > -1e-6 * np.max(np.abs(K))


def _fd_stiffness(model, q, k_c, h=1e-6):
    """Hessian of the elastic energy of linear springs under a rigid twist of the
    platform about C, built from the displaced geometry (no wrench matrix)."""
    p = model.params
    R0 = np.array(model.rotation(q).full())
    rOB0 = np.array(model.cable_attachments(q).full())
    rOC0 = np.array([0.0, 0.0, q[3]])
    r_CB_body = R0.T @ (rOB0 - rOC0[:, None])
    A = np.array([[p.Ra * np.cos(f), p.Ra * np.sin(f), 0.0] for f in p.phi]).T
    S0 = np.linalg.norm(rOB0 - A, axis=0)
    k = p.E * p.A_a / S0

    def energy(d):
        Rd = scipy.linalg.expm(np.array([[0, -d[5], d[4]], [d[5], 0, -d[3]], [-d[4], d[3], 0]]))
        rOB = (rOC0 + d[:3])[:, None] + Rd @ R0 @ r_CB_body
        dS = np.linalg.norm(rOB - A, axis=0) - S0
        return (
            0.5 * np.sum(k * dS**2) + 0.5 * p.k_s * d[2] ** 2 + 0.5 * k_c * (d[0] ** 2 + d[1] ** 2)
        )

    K = np.zeros((6, 6))
    E = np.eye(6) * h
    for i in range(6):
        for j in range(6):
            K[i, j] = (
                energy(E[i] + E[j])
                - energy(E[i] - E[j])
                - energy(-E[i] + E[j])
                + energy(-E[i] - E[j])
            ) / (4 * h * h)
    return K


def test_eigen_stiffness_matches_finite_difference_stiffness(model, rng):
    k_c = 1e7
    for q in random_poses(rng, 4, h1=(0.4, 0.4)):
        K_fd = _fd_stiffness(model, q, k_c)
        K = stiffness_matrix(model, q, k_c=k_c)
        np.testing.assert_allclose(K, K_fd, rtol=2e-4, atol=2e-2)
        # Table I literally: F = inv(K), torsional k = 1 / eig(F22)
        F22 = np.linalg.inv(K_fd)[3:, 3:]
        k_tor_fd = np.sort(1.0 / np.linalg.eigvalsh(0.5 * (F22 + F22.T)))
        _, k_tor = eigen_stiffness(model, q, k_c=k_c)
        np.testing.assert_allclose(k_tor, k_tor_fd, rtol=1e-3)
        # the exact limit k_c -> inf is the limit of finite k_c
        _, k_inf = eigen_stiffness(model, q)
        _, k_big = eigen_stiffness(model, q, k_c=1e12)
        np.testing.assert_allclose(k_inf, k_big, rtol=1e-6)


def test_linear_stiffness_limits(model):
    k_lin, _ = eigen_stiffness(model, model.home)
    assert np.isinf(k_lin[1]) and np.isinf(k_lin[2])
    # along z: the spring plus the vertical components of the cables
    S = np.array(model.cable_lengths(model.home).full()).ravel()
    s = np.array(model.cable_directions(model.home).full())
    p = model.params
    assert k_lin[0] == pytest.approx(p.k_s + np.sum(p.E * p.A_a / S * s[2] ** 2), rel=1e-9)


def test_kr_min_symmetric_in_gamma_at_alpha_zero(params):
    b = np.linspace(-np.pi / 3, np.pi / 3, 21)
    B, G = np.meshgrid(b, b, indexing="ij")
    qs = np.column_stack([np.zeros(B.size), B.ravel(), G.ravel(), np.full(B.size, 0.4)])
    kr = torsional_stiffness_batch(params, qs)[:, 0].reshape(B.shape)
    np.testing.assert_allclose(kr, kr[:, ::-1], rtol=1e-9)


def test_batch_equals_per_pose(model, params, rng):
    qs = random_poses(rng, 50, h1=(0.4, 0.4))
    batch = torsional_stiffness_batch(params, qs)
    single = np.array([eigen_stiffness(model, q)[1] for q in qs])
    np.testing.assert_allclose(batch, single, rtol=1e-10)


def test_global_index_invariant_to_grid_refinement(params):
    """Stated tolerance: the (13, 9, 9) default and a (32, 24, 24) grid agree to 1 %."""
    coarse = global_stiffness_index(params, (13, 9, 9))
    fine = global_stiffness_index(params, (32, 24, 24))
    assert abs(coarse - fine) / fine < 0.01
    assert 50 < fine < 500  # N m/rad


def test_design_sweep_small(params):
    res = design_sweep(params, n_nu=5, ws=(5, 4, 4), refine=True)
    assert res.index.shape == (5, 5)
    assert res.best_ordered[0] <= res.best_ordered[1] + 1e-12
    assert res.best_any[2] >= res.best_ordered[2]
    assert res.refined[0] <= res.refined[1] + 1e-6
    assert res.refined[2] >= res.best_ordered[2] - 1e-9


def test_static_feasibility_batch_matches_allocator(model, rng):
    qs = random_poses(rng, 60, h1=(0.4, 0.4))
    batch = static_feasibility_batch(model, qs)
    alloc = Allocator(model, "realtime")
    single = [
        alloc.solve(q, np.zeros(4), np.array(model.gravity(q).full()).ravel()).success for q in qs
    ]
    np.testing.assert_array_equal(batch, single)
    assert static_feasibility_batch(model, model.home[None])[0]


def test_dynamic_feasibility_falls_with_speed(model):
    fr = dynamic_feasibility(model, periods=(10.0, 0.1), n=100)
    assert fr[10.0] == 1.0 and fr[0.1] < 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n": (1, 4, 4)}, r"needs three integers >= 2"),
        ({"n": (4, 4)}, r"three integers"),
        ({"n": (4.5, 4, 4)}, r"needs three integers >= 2"),
        ({"nu": (1.0, 4.0)}, r"nu = \[1.0, 4.0\] must be two angles in \[0, pi\] rad"),
    ],
)
def test_bad_grids_and_nu_raise(params, kwargs, match):
    with pytest.raises(ParameterError, match=match):
        global_stiffness_index(params, **kwargs)


def test_bad_design_options_raise(params):
    with pytest.raises(ParameterError, match=r"n_nu = 2 must be an integer >= 3"):
        design_sweep(params, n_nu=2)
    with pytest.raises(ParameterError, match=r"nu_range"):
        design_sweep(params, nu_range=(2.0, 1.0))
    with pytest.raises(ValueError, match=r"nu1 <= nu2"):
        CpppmsModel(params.replace(nu1=2.0, nu2=1.0))
    qs, _ = workspace_grid((3, 3, 3))
    assert qs.shape == (27, 4)
