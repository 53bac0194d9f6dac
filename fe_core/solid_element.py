"""The displacement element of the finger's solids: P2 (10 nodes) or the 3-D
Crouzeix–Raviart element (P2 enriched with the four cubic face bubbles and the quartic cell
bubble, 15 nodes: scikit-fem ``ElementTetCCR``).

Why CCR (issue 20, item 1): with a linear discontinuous pressure it is inf–sup stable in 3-D
(β_h ≈ 0.34, ``fe_core.mixed_forms``), so the soft tissue's constraint is the best linear fit
of J − 1 per element instead of P2–P0's element mean, without locking (P2–P1disc is plain P2
and locks). The whole mesh uses the element (bone, nail and HCT too): a face bubble is shared
by the two elements of its face, so an element without it would be non-conforming.

Numbering (both elements, scikit-fem): vertices (the mesh nodes), then one node per edge
(midpoint), then for CCR one per facet (centroid) and one per element (centroid); vector DOF =
3·node + component. CCR's first nv + ne nodes are at P2's places, but its basis is nodal on
all 15 points, so its vertex and edge functions are *not* P2's: a P2 field is carried over by
interpolation (its values at the face and cell centroids), not by zero-padding.
"""
from __future__ import annotations

import numpy as np

__all__ = ["ELEMENTS", "scalar_element", "static_intorder", "element_of_size",
           "scalar_basis", "n_scalar_nodes"]

ELEMENTS = ("p2", "ccr")

#: quadrature degree of the static (finite-strain) element groups: P2 strains are linear (2,
#: as before); CCR gradients are cubic, so their linear stiffness is degree 6 (what
#: ``fe_core.mixed_forms`` measured with)
_STATIC_INTORDER = {"p2": 2, "ccr": 6}


def scalar_element(name: str):
    """The scalar scikit-fem element of ``name`` ('p2' or 'ccr')."""
    from skfem import ElementTetCCR, ElementTetP2
    if name == "p2":
        return ElementTetP2()
    if name == "ccr":
        return ElementTetCCR()
    raise ValueError(f"solid element {name!r}: one of {ELEMENTS}")


def static_intorder(name: str) -> int:
    """Quadrature degree of the static stage's element groups for element ``name``."""
    if name not in _STATIC_INTORDER:
        raise ValueError(f"solid element {name!r}: one of {ELEMENTS}")
    return _STATIC_INTORDER[name]


def n_scalar_nodes(sm, name: str) -> int:
    """Nodes of the scalar basis of ``name`` on the scikit-fem mesh ``sm``."""
    n = sm.nvertices + sm.nedges
    if name == "ccr":
        n += sm.nfacets + sm.nelements
    elif name != "p2":
        raise ValueError(f"solid element {name!r}: one of {ELEMENTS}")
    return n


def element_of_size(sm, n_vector_dofs: int) -> str:
    """Which element a displacement vector of ``n_vector_dofs`` entries on ``sm`` belongs to
    (the two have different node counts on every mesh); ValueError if neither."""
    for name in ELEMENTS:
        if n_vector_dofs == 3 * n_scalar_nodes(sm, name):
            return name
    raise ValueError(f"a displacement of {n_vector_dofs} DOFs is neither P2 "
                     f"({3 * n_scalar_nodes(sm, 'p2')}) nor CCR ({3 * n_scalar_nodes(sm, 'ccr')}) "
                     "on this mesh")


def scalar_basis(sm, name: str, intorder: int, vector: bool = False):
    """scikit-fem Basis of element ``name`` on ``sm`` (vector: ``ElementVector`` of it)."""
    from skfem import Basis, ElementVector
    e = scalar_element(name)
    return Basis(sm, ElementVector(e) if vector else e, intorder=intorder)


def facet_index(sm, tri: np.ndarray) -> np.ndarray:
    """Index in ``sm.facets`` of each triangle (k, 3) of mesh nodes (any vertex order)."""
    f = np.sort(np.asarray(sm.facets), axis=0)
    t = np.sort(np.asarray(tri, dtype=np.int64), axis=1)
    n = int(sm.nvertices)
    key_f = (f[0] * n + f[1]) * n + f[2]
    key_t = (t[:, 0] * n + t[:, 1]) * n + t[:, 2]
    order = np.argsort(key_f)
    pos = np.searchsorted(key_f[order], key_t)
    pos = np.minimum(pos, len(order) - 1)
    idx = order[pos]
    if np.any(key_f[idx] != key_t):
        raise ValueError("a triangle is not a facet of the mesh")
    return idx
