"""Element, assembly and loads: patch test, follower-pressure stiffness, consistent tangent."""

import numpy as np
import pytest
from macro_reference import S0, G, K

from macro.assembly import internal_force, kinematics, stiffness
from macro.element import GAUSS_XI, geometry, shape, shape_grad
from macro.loads import pressure_force, pressure_stiffness
from macro.material import NeoHookean
from macro.mesh import distort, rectangle
from macro.problem import Problem
from macro.solver import solve
from macro.spec import SolverSpec


def test_shape_functions_and_geometry():
    N = shape(GAUSS_XI)
    np.testing.assert_allclose(N.sum(axis=1), 1.0)
    np.testing.assert_allclose(shape_grad(GAUSS_XI).sum(axis=1), 0.0, atol=1e-15)
    mesh = distort(rectangle(0.3, 0.2, 5, 4), 0.3, seed=1)
    geom = geometry(mesh)
    assert geom.dV.sum() == pytest.approx(0.3 * 0.2, rel=1e-13)
    # gradients reproduce a linear field exactly: grad X = I
    XdN = np.einsum("eaI,egaJ->egIJ", mesh.X[mesh.elements], geom.dNdX)
    np.testing.assert_allclose(XdN, np.broadcast_to(np.eye(2), XdN.shape), atol=1e-12)


def test_mesh_sets_and_edge_orientation():
    mesh = rectangle(2.0, 1.0, 4, 3)
    ns = mesh.node_sets
    assert np.all(mesh.X[ns["left"], 0] == 0) and np.all(mesh.X[ns["right"], 0] == 2.0)
    assert np.all(mesh.X[ns["bottom"], 1] == 0) and np.all(mesh.X[ns["top"], 1] == 1.0)
    assert mesh.X[ns["top_right"][0]].tolist() == [2.0, 1.0]
    # counter-clockwise edges: unit pressure gives outward-normal forces -p n l summed per side
    x = mesh.X
    for side, n in (("left", (-1, 0)), ("right", (1, 0)), ("bottom", (0, -1)), ("top", (0, 1))):
        f = pressure_force(x, mesh.edges[side], 1.0).reshape(-1, 2).sum(axis=0)
        length = 1.0 if side in ("left", "right") else 2.0
        np.testing.assert_allclose(f, -np.array(n) * length, atol=1e-14)


@pytest.mark.parametrize("fbar", [False, True])
def test_patch_test_distorted_mesh(fbar):
    """A homogeneous deformation imposed on the boundary of a distorted mesh is reproduced exactly."""
    mesh = distort(rectangle(1.0, 1.0, 4, 4), 0.35, seed=7)
    Fh = np.array([[1.12, 0.21], [-0.07, 0.91]])
    ns = mesh.node_sets
    boundary = np.unique(np.concatenate([ns[k] for k in ("left", "right", "bottom", "top")]))
    dofs = (2 * boundary[:, None] + np.arange(2)).ravel()
    target = (mesh.X @ (Fh - np.eye(2)).T).ravel()
    problem = Problem(mesh=mesh, prescribed_dofs=dofs, prescribed_values=lambda lam: lam * target[dofs], steps=2)
    mat = NeoHookean(mesh.n_points, G, K, sigma0=S0, fibre_modulus=2e7, fibre_angle=0.4)
    res = solve(problem, mat, SolverSpec(tol=1e-12, fbar=fbar, predictor="none"))
    assert res.finished
    rec = res.final
    np.testing.assert_allclose(rec.F, np.broadcast_to(Fh, rec.F.shape), atol=1e-11)
    np.testing.assert_allclose(
        rec.P, np.broadcast_to(mat.stress(Fh[None])[0], rec.P.shape), atol=1e-11 * np.abs(rec.P).max()
    )
    np.testing.assert_allclose(rec.E, Fh - np.eye(2), atol=1e-12)


def test_uniform_stress_gives_no_interior_force():
    mesh = distort(rectangle(1.0, 1.0, 4, 4), 0.3, seed=2)
    geom = geometry(mesh)
    u = np.zeros(mesh.n_dofs)
    kin = kinematics(geom, u)
    P = np.broadcast_to(np.array([[1.0, 0.3], [0.2, -2.0]]), (mesh.n_elements, 4, 2, 2))
    f = internal_force(geom, kin, P, mesh.n_dofs).reshape(-1, 2)
    ns = mesh.node_sets
    boundary = np.unique(np.concatenate([ns[k] for k in ("left", "right", "bottom", "top")]))
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    np.testing.assert_allclose(f[interior], 0.0, atol=1e-14)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-14)


def test_follower_pressure_stiffness_against_finite_differences():
    rng = np.random.default_rng(4)
    n_nodes = 6
    x = rng.standard_normal((n_nodes, 2))
    segments = np.array([[0, 1], [1, 2], [2, 3], [4, 5]])
    p = 1.7e5
    K = pressure_stiffness(n_nodes, segments, p).toarray()
    h = 1e-6
    Kfd = np.empty((2 * n_nodes, 2 * n_nodes))
    for j in range(2 * n_nodes):
        dx = np.zeros(2 * n_nodes)
        dx[j] = h
        Kfd[:, j] = (
            pressure_force(x + dx.reshape(-1, 2), segments, p) - pressure_force(x - dx.reshape(-1, 2), segments, p)
        ) / (2 * h)
    np.testing.assert_allclose(K, Kfd, atol=1e-9 * p)
    assert np.abs(K - K.T).max() > 0.1 * p  # a follower load stiffness is not symmetric
    # a segment's force is -p n l in the current configuration
    f = pressure_force(x, segments[:1], p).reshape(-1, 2)
    d = x[1] - x[0]
    n_l = np.array([d[1], -d[0]])
    np.testing.assert_allclose(f[0] + f[1], -p * n_l)


@pytest.mark.parametrize("fbar", [False, True])
def test_assembled_tangent_against_finite_differences(fbar):
    mesh = distort(rectangle(1.0, 0.8, 3, 2), 0.3, seed=5)
    geom = geometry(mesh)
    mat = NeoHookean(mesh.n_points, G, K, sigma0=S0, fibre_modulus=3e7, fibre_angle=0.5)
    rng = np.random.default_rng(0)
    u = 0.05 * rng.standard_normal(mesh.n_dofs)
    segs, p = mesh.edges["left"], S0

    def residual(u):
        kin = kinematics(geom, u, fbar)
        P = mat.stress(kin.F_mat.reshape(-1, 2, 2)).reshape(-1, 4, 2, 2)
        return internal_force(geom, kin, P, mesh.n_dofs) - pressure_force(mesh.X + u.reshape(-1, 2), segs, p)

    kin = kinematics(geom, u, fbar)
    Fm = kin.F_mat.reshape(-1, 2, 2)
    Kt = (
        stiffness(
            geom, kin, mat.stress(Fm).reshape(-1, 4, 2, 2), mat.tangent(Fm).reshape(-1, 4, 2, 2, 2, 2), mesh.n_dofs
        )
        - pressure_stiffness(mesh.n_nodes, segs, p)
    ).toarray()
    h = 1e-7
    Kfd = np.empty_like(Kt)
    for j in range(mesh.n_dofs):
        du = np.zeros(mesh.n_dofs)
        du[j] = h
        Kfd[:, j] = (residual(u + du) - residual(u - du)) / (2 * h)
    assert np.abs(Kt - Kfd).max() < 1e-6 * np.abs(Kt).max()
