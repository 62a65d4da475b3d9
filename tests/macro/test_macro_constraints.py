"""Prescribed dofs and ties eliminated by u = T a + g(lambda)."""

import numpy as np
import pytest

from macro.constraints import build_constraints
from macro.mesh import rectangle
from macro.scenes import build_problem


def test_ties_chain_and_prescribed_class():
    # u1 = u0, u2 = 2 u1, u3 prescribed, u4 = u3 -> u4 prescribed too; u5 free
    c = build_constraints(
        6,
        np.array([3]),
        lambda lam: np.array([0.5 * lam]),
        ties=np.array([[1, 0], [2, 1], [4, 3]]),
        tie_coefs=np.array([1.0, 2.0, 1.0]),
    )
    assert c.n_free == 2
    u = c.expand(np.array([1.0, 7.0]), 1.0)
    assert u[1] == u[0] and u[2] == 2 * u[0]
    assert u[3] == 0.5 and u[4] == 0.5
    assert u[5] in (1.0, 7.0) and u[0] in (1.0, 7.0) and u[0] != u[5]


def test_redundant_consistent_constraints_accepted_conflicts_refused():
    # the same dof twice with equal values, a tie between two equally prescribed dofs
    c = build_constraints(4, np.array([0, 0, 1]), lambda lam: np.array([lam, lam, lam]), ties=np.array([[1, 0]]))
    assert c.n_free == 2
    with pytest.raises(ValueError, match="prescribed twice"):
        build_constraints(4, np.array([0, 1]), lambda lam: np.array([lam, 2 * lam]), ties=np.array([[1, 0]]))
    with pytest.raises(ValueError, match="contradicts"):
        build_constraints(
            3,
            np.array([], dtype=int),
            lambda lam: np.zeros(0),
            ties=np.array([[1, 0], [1, 0]]),
            tie_coefs=np.array([1.0, 2.0]),
        )
    with pytest.raises(ValueError, match="lie in"):
        build_constraints(3, np.array([5]), lambda lam: np.zeros(1))


def test_shear_scene_ties():
    mesh = rectangle(1.0, 1.0, 3, 2)
    pb = build_problem("shear", mesh, 1e5, 0.2, 4)
    c = pb.constraints()
    # free: interior + left/right edge interior nodes (tied pairs) + one shared top u_y
    assert c.n_free == 2 * 2 + 2 * 1 + 1
    a = np.arange(1.0, c.n_free + 1)
    u = c.expand(a, 1.0).reshape(-1, 2)
    ns = mesh.node_sets
    np.testing.assert_array_equal(u[ns["right"]], u[ns["left"]])
    assert np.ptp(u[ns["top"], 1]) == 0.0
    np.testing.assert_allclose(u[ns["top"], 0], 0.2)
    np.testing.assert_array_equal(u[ns["bottom"]], 0.0)


def test_isochoric_prescription_keeps_area():
    mesh = rectangle(0.05, 0.1, 2, 2)
    pb = build_problem("isochoric", mesh, 1e5, 0.3, 4)
    c = pb.constraints()
    for lam in (0.25, 1.0):
        u = c.expand(np.zeros(c.n_free), lam).reshape(-1, 2)
        W = 0.05 + u[mesh.node_sets["top_right"][0], 0]
        H = 0.1 + u[mesh.node_sets["top_right"][0], 1]
        assert W * H == pytest.approx(0.05 * 0.1, rel=1e-13)


def test_scene_rules_in_builder():
    mesh = rectangle(1.0, 1.0, 1, 1)
    with pytest.raises(ValueError, match="scene must be one of"):
        build_problem("triaxial", mesh, 1e5, 0.1, 1)
    with pytest.raises(ValueError, match="platen is only defined"):
        build_problem("shear", mesh, 1e5, 0.1, 1, platen="rough")
    with pytest.raises(ValueError, match="strain must be < 1"):
        build_problem("oedometer", mesh, 1e5, 1.0, 1)
    with pytest.raises(ValueError, match="mesh.width"):
        rectangle(-1.0, 1.0, 1, 1)
