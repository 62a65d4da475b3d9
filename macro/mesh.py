"""Structured quadrilateral meshes of a rectangle.

The domain is [0, W] x [0, H] in the reference configuration (plane, unit thickness). Nodes are
numbered row by row, node (i, j) at X = (i W / nx, j H / ny) has index j (nx + 1) + i; element
(i, j) has index j nx + i and its four nodes are listed counter-clockwise,
``[n(i, j), n(i+1, j), n(i+1, j+1), n(i, j+1)]``, matching the reference square of
:mod:`macro.element`.

Named node sets: ``left``, ``right`` (ordered by increasing Y), ``bottom``, ``top`` (ordered by
increasing X), and the corners ``bottom_left``, ``bottom_right``, ``top_left``, ``top_right``
(one-element arrays). Boundary edges (two-node segments) are stored oriented counter-clockwise
around the domain, so that the outward normal of a segment from x_a to x_b is
n = (dy, -dx) / |dx|; this is what the follower pressure of :mod:`macro.loads` relies on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Mesh", "rectangle", "distort"]


@dataclass(frozen=True)
class Mesh:
    """A quadrilateral mesh: plain arrays.

    Attributes
    ----------
    X : (n_nodes, 2) float64
        Reference node coordinates [m].
    elements : (n_elements, 4) int64
        Node indices of each element, counter-clockwise.
    node_sets : dict[str, (k,) int64]
        Named boundary node sets (see the module docstring).
    edges : dict[str, (k, 2) int64]
        Boundary segments of each side, oriented counter-clockwise around the domain.
    width, height : float
        Size of the rectangle [m].
    nx, ny : int
        Elements along x and y.
    """

    X: np.ndarray
    elements: np.ndarray
    node_sets: dict = field(default_factory=dict)
    edges: dict = field(default_factory=dict)
    width: float = 0.0
    height: float = 0.0
    nx: int = 0
    ny: int = 0

    @property
    def n_nodes(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.elements.shape[0])

    @property
    def n_dofs(self) -> int:
        """Two displacement components per node; dof index = 2 node + component."""
        return 2 * self.n_nodes

    @property
    def n_points(self) -> int:
        """Gauss points: 4 per element, element-major."""
        return 4 * self.n_elements


def rectangle(width: float, height: float, nx: int, ny: int) -> Mesh:
    """Structured nx x ny mesh of four-node quadrilaterals on [0, width] x [0, height].

    Parameters
    ----------
    width, height : float
        Rectangle size [m], > 0.
    nx, ny : int
        Number of elements along x and y, >= 1.

    Returns
    -------
    Mesh
    """
    if not (width > 0.0 and np.isfinite(width)):
        raise ValueError(f"mesh.width must be a finite number > 0, got {width!r}")
    if not (height > 0.0 and np.isfinite(height)):
        raise ValueError(f"mesh.height must be a finite number > 0, got {height!r}")
    for name, val in (("nx", nx), ("ny", ny)):
        if int(val) != val or val < 1:
            raise ValueError(f"mesh.{name} must be an integer >= 1, got {val!r}")
    nx, ny = int(nx), int(ny)
    xs = np.linspace(0.0, float(width), nx + 1)
    ys = np.linspace(0.0, float(height), ny + 1)
    gx, gy = np.meshgrid(xs, ys)  # rows = j, columns = i
    X = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)

    def nid(i, j):
        return j * (nx + 1) + i

    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny))
    ii, jj = ii.ravel(), jj.ravel()
    elements = np.column_stack([nid(ii, jj), nid(ii + 1, jj), nid(ii + 1, jj + 1), nid(ii, jj + 1)]).astype(np.int64)

    bottom = nid(np.arange(nx + 1), 0).astype(np.int64)
    top = nid(np.arange(nx + 1), ny).astype(np.int64)
    left = nid(0, np.arange(ny + 1)).astype(np.int64)
    right = nid(nx, np.arange(ny + 1)).astype(np.int64)
    node_sets = {
        "left": left,
        "right": right,
        "bottom": bottom,
        "top": top,
        "bottom_left": np.array([nid(0, 0)], dtype=np.int64),
        "bottom_right": np.array([nid(nx, 0)], dtype=np.int64),
        "top_left": np.array([nid(0, ny)], dtype=np.int64),
        "top_right": np.array([nid(nx, ny)], dtype=np.int64),
    }
    # Counter-clockwise traversal: bottom left->right, right bottom->top,
    # top right->left, left top->bottom.
    edges = {
        "bottom": np.column_stack([bottom[:-1], bottom[1:]]),
        "right": np.column_stack([right[:-1], right[1:]]),
        "top": np.column_stack([top[1:], top[:-1]])[::-1].copy(),
        "left": np.column_stack([left[1:], left[:-1]])[::-1].copy(),
    }
    return Mesh(
        X=X, elements=elements, node_sets=node_sets, edges=edges, width=float(width), height=float(height), nx=nx, ny=ny
    )


def distort(mesh: Mesh, amplitude: float, seed: int = 0) -> Mesh:
    """Move the interior nodes of a mesh at random, keeping the boundary straight.

    Parameters
    ----------
    mesh : Mesh
    amplitude : float
        Largest displacement of a node as a fraction of the element size (< 0.5 keeps the
        elements convex).
    seed : int
        Seed of the random generator (deterministic).

    Returns
    -------
    Mesh
        Same topology and node sets, new reference coordinates.
    """
    if not 0.0 <= amplitude < 0.5:
        raise ValueError(f"amplitude must be in [0, 0.5), got {amplitude!r}")
    rng = np.random.default_rng(seed)
    boundary = np.unique(np.concatenate([mesh.node_sets[k] for k in ("left", "right", "bottom", "top")]))
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    h = np.array([mesh.width / mesh.nx, mesh.height / mesh.ny])
    X = mesh.X.copy()
    X[interior] += amplitude * h * rng.uniform(-1.0, 1.0, size=(interior.size, 2))
    return Mesh(
        X=X,
        elements=mesh.elements,
        node_sets=mesh.node_sets,
        edges=mesh.edges,
        width=mesh.width,
        height=mesh.height,
        nx=mesh.nx,
        ny=mesh.ny,
    )
