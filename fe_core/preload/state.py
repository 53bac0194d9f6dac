"""The converged static grip (``PreloadState``, saved and loaded as ``.npz``), the unloaded
pose, and the checks of a stored state against the current code (``equilibrium_check``,
``stiffness_modes``).

Grip force (definition)
-----------------------
``grip_force_N`` = |Σ_i t_N,i n_i|: the magnitude of the resultant *normal* contact force the
finger exerts on the handle, what a force-instrumented handle (as in the experiments [22])
measures as grip. Friction is excluded (it is a reaction to the tangential sliding tendency, not
the squeezing effort); the total resultant |Σ f_i| and the sum of magnitudes Σ t_N are stored
too (``grip_total_force_N``, ``normal_force_sum_N``) — the latter is larger since the finger
wraps ~100° of the handle and the normals partly cancel.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from ..atomic import atomic_write
from ..contact import OPEN, ContactHistory, max_penetration
from .linear_solver import _PressureCondensation
from .params import JOINT_ORDER
from .post import element_mean_pressure, joint_rotations, min_principal_log_strain
from .problem import FlexionControl, PreloadSetup


# ----------------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PreloadState:
    """A converged static grip (SI). Arrays are per contact-candidate node where prefixed
    ``contact_`` (status 0 open, 1 stick, 2 slip, as ``fe_core.contact``)."""
    mesh_hash: str
    q: np.ndarray                       # reduced unknowns (restart vector)
    displacement_m: np.ndarray          # (3 N_P2,) FE displacement, DOF 3·node + component
    pressure_Pa: np.ndarray             # (n_soft_elements,) element pressures p = U'(θ)
    moment_ratio: tuple[float, float, float]
    moment_scale_Nm: float              # s; M_j = s r_j
    moments_Nm: tuple[float, float, float]  # DIP, PIP, MCP
    grip_force_N: float                 # |Σ t_N n| (see module docstring)
    grip_total_force_N: float           # |Σ f_c| incl. friction
    normal_force_sum_N: float           # Σ t_N
    contact_node_ids: np.ndarray
    contact_normal_force_N: np.ndarray
    contact_pressure_Pa: np.ndarray
    contact_status: np.ndarray
    contact_gap_m: np.ndarray
    contact_normal: np.ndarray          # (k, 3) outward handle normal at the node
    contact_tangential_force_N: np.ndarray  # (k, 3)
    contact_multipliers_N: np.ndarray   # AL history (restart)
    contact_stick_points_m: np.ndarray  # (k, 3) friction history (restart)
    max_contact_pressure_Pa: tuple[float, float, float]   # distal, middle, proximal
    max_compressive_log_strain: float   # −min principal log strain over soft tissue (> 0)
    max_compressive_log_strain_per_segment: tuple[float, float, float]
    max_penetration_m: float
    penetration_tol_m: float
    joint_rotations_rad: dict           # |θ| of each end-face reference point
    palm_displacement_m: np.ndarray     # (3,)
    palm_link_force_N: np.ndarray       # (3,) force of the links on M
    newton_iterations: int
    n_steps: int
    n_cutbacks: int
    wall_time_s: float
    history: tuple = ()
    uncovered_min_gap_m: float = float("inf")  # smallest gap of skin nodes outside the
                                               # contact candidates (must stay > 0)
    flexion_rad: tuple = ()             # relative flexion φ_dip, φ_pip, φ_mcp
    mean_flexion_rad: float = 0.0       # the controlled ψ = Σ r_j φ_j / Σ r_j
    pressure_order: int = 0             # soft-tissue pressure of the solve (PreloadParams);
                                        # 0 for files written before it was stored
    contact_nodes: str = "vertices"     # PreloadParams.contact_nodes of the solve
    element: str = "p2"                 # PreloadParams.element of the solve (DOF layout of
                                        # q and displacement_m); 'p2' for older files

    @property
    def max_joint_rotation_rad(self) -> float:
        return float(max(self.joint_rotations_rad.values())) if self.joint_rotations_rad else 0.0

    @property
    def n_in_contact(self) -> int:
        return int(np.sum(self.contact_status != OPEN))

    def contact_resultant_N(self) -> np.ndarray:
        """Σ (t_N n + f_T): force of the handle on the finger (N)."""
        return (self.contact_normal_force_N[:, None] * self.contact_normal
                + self.contact_tangential_force_N).sum(axis=0)

    # ------------------------------------------------------------------ persistence
    _ARRAYS = ("q", "displacement_m", "pressure_Pa", "contact_node_ids",
               "contact_normal_force_N", "contact_pressure_Pa", "contact_status",
               "contact_gap_m", "contact_normal", "contact_tangential_force_N",
               "contact_multipliers_N", "contact_stick_points_m", "palm_displacement_m",
               "palm_link_force_N")

    def save(self, path) -> None:
        """Atomic ``.npz`` (temporary file in the same folder + ``os.replace``)."""
        path = Path(path)
        scal = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in self._ARRAYS}
        payload = {k: np.asarray(getattr(self, k)) for k in self._ARRAYS}
        payload["__scalars__"] = np.array(json.dumps(scal, default=_json_default))
        atomic_write(path, lambda fh: np.savez(fh, **payload))

    @classmethod
    def load(cls, path) -> "PreloadState":
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            scal = json.loads(str(data.pop("__scalars__")))
        except Exception as err:
            raise ValueError(f"PreloadState file {path} is unreadable or corrupt: {err!r}") \
                from err
        for k in ("moment_ratio", "moments_Nm", "max_contact_pressure_Pa",
                  "max_compressive_log_strain_per_segment", "flexion_rad"):
            scal[k] = tuple(scal[k])
        scal["history"] = tuple(scal["history"])
        return cls(**scal, **data)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


def _clean_history(hist) -> tuple:
    """Records as plain JSON-able dicts (floats, ints, strings, lists)."""
    return tuple(json.loads(json.dumps(h, default=_json_default)) for h in hist)


def _make_state(setup: PreloadSetup, q: np.ndarray, s: float, cstate, history: ContactHistory,
                stats: dict, hist: Sequence) -> PreloadState:
    prob = setup.problem
    full = prob.full(q, 0.0)
    u = full[:setup.n_fe]
    pres = [element_mean_pressure(setup.groups[i], full) for i in setup.soft_group_index]
    pressure = np.concatenate(pres) if pres else np.zeros(0)
    cc = prob.contact
    ids = cc.node_dofs[:, 0] // 3
    seg = setup.node_segment[ids]
    pmax = tuple(float(cstate.pressure[seg == k].max(initial=0.0)) for k in range(3))
    eseg = np.asarray(setup.mesh.element_segment)
    strain_seg = [0.0, 0.0, 0.0]
    for i in setup.soft_group_index:
        g = setup.groups[i]
        e = min_principal_log_strain(g, u)
        elems = setup.mesh.group_elements(g.name)
        for k in range(3):
            sel = eseg[elems] == k
            if np.any(sel):
                strain_seg[k] = max(strain_seg[k], float(-e[sel].min()))
    fN = (cstate.normal_force[:, None] * cstate.normal).sum(axis=0)
    uM = q[setup.layout["palm"]]
    links = setup.palm_links
    r = np.asarray(setup.params.moment_ratio, float)
    phi = tuple(float(q[setup.layout[f"{j}_flex"].start]) for j in JOINT_ORDER)
    return PreloadState(
        mesh_hash=setup.mesh.content_hash() if hasattr(setup.mesh, "content_hash") else "",
        q=np.array(q), displacement_m=np.array(u), pressure_Pa=pressure,
        moment_ratio=tuple(float(x) for x in r), moment_scale_Nm=float(s),
        moments_Nm=tuple(float(s * x) for x in r),
        grip_force_N=float(np.linalg.norm(fN)),
        grip_total_force_N=float(np.linalg.norm(cstate.total_force)),
        normal_force_sum_N=float(cstate.normal_force.sum()),
        contact_node_ids=ids.copy(), contact_normal_force_N=cstate.normal_force.copy(),
        contact_pressure_Pa=cstate.pressure.copy(), contact_status=cstate.status.copy(),
        contact_gap_m=cstate.gap.copy(), contact_normal=cstate.normal.copy(),
        contact_tangential_force_N=cstate.tangential_force.copy(),
        contact_multipliers_N=history.multipliers.copy(),
        contact_stick_points_m=history.stick_points.copy(),
        max_contact_pressure_Pa=pmax, max_compressive_log_strain=float(max(strain_seg)),
        max_compressive_log_strain_per_segment=tuple(strain_seg),
        max_penetration_m=max_penetration(cstate),
        penetration_tol_m=cc.params.penetration_tol_m,
        joint_rotations_rad=joint_rotations(q, setup.layout),
        palm_displacement_m=np.array(uM),
        palm_link_force_N=-(links["K_ground"] + links["K_L"]) @ uM,
        newton_iterations=int(stats.get("iterations", 0)), n_steps=int(stats.get("steps", 0)),
        n_cutbacks=int(stats.get("cutbacks", 0)), wall_time_s=float(stats.get("wall", 0.0)),
        history=_clean_history(hist), flexion_rad=phi,
        uncovered_min_gap_m=_uncovered_min_gap(setup, u),
        mean_flexion_rad=float(np.dot(r, phi) / r.sum()),
        pressure_order=int(setup.params.pressure_order),
        contact_nodes=str(setup.params.contact_nodes), element=str(setup.params.element))


def _uncovered_min_gap(setup: PreloadSetup, u: np.ndarray) -> float:
    """Smallest gap (m) to the covered handle of the skin nodes that are *not* contact
    candidates: they are not checked for contact, so a grip that brings one of them to the
    surface (g ≤ 0) is invalid (``preload_to_grips`` refuses it)."""
    if setup.skin is not None:
        pts, skin = setup.skin.points_m, np.unique(setup.skin.facets)
    else:   # the vertex-contact model's own check (its midpoints are not contact points)
        pts = np.asarray(setup.mesh.points, dtype=float)
        skin = np.unique(np.asarray(setup.mesh.skin_facets)[:, :3])
    other = np.setdiff1d(skin, setup.problem.contact.node_dofs[:, 0] // 3)
    if other.size == 0:
        return float("inf")
    x = pts[other] + u.reshape(-1, 3)[other]
    R = setup.problem.contact.params.radius_m
    return float((np.linalg.norm(x[:, :2], axis=1) - R).min())


def zero_state(setup: PreloadSetup) -> PreloadState:
    """The unloaded grip pose (s = 0, no contact force) as a PreloadState."""
    prob = setup.problem
    q = np.zeros(setup.T.shape[1])
    cc = prob.contact
    st = prob.contact_state(q, 0.0)
    return _make_state(setup, q, 0.0, st, cc.history, {}, ())


# ----------------------------------------------------------------------------------------------
# Checks of a stored state
# ----------------------------------------------------------------------------------------------

@contextlib.contextmanager
def _at_state(setup: PreloadSetup, state: PreloadState):
    """(FlexionControl, z = [q; s]) to evaluate the bordered problem at a stored state with
    its own friction history; the setup's contact history is restored afterwards."""
    prob = setup.problem
    saved = prob.get_history()
    try:
        prob.set_history(ContactHistory(np.array(state.contact_multipliers_N, dtype=float),
                                        np.array(state.contact_stick_points_m, dtype=float)))
        ctl = FlexionControl(prob)
        ctl.psi_path = (state.mean_flexion_rad, state.mean_flexion_rad)
        yield ctl, np.concatenate([np.asarray(state.q, float), [state.moment_scale_Nm]])
    finally:
        prob.set_history(saved)


def stiffness_modes(setup: PreloadSetup, state: PreloadState, k: int = 4,
                    shift: float = -1.0) -> list[dict]:
    """The k eigenpairs of the load-controlled tangent at ``state`` nearest ``shift``
    (symmetric part, element pressures condensed), with where each mode lives.

    A diagnostic of limit points and spurious modes: at a limit load in the moment scale one
    eigenvalue crosses zero; a *global* mode there (joint rotations, segments sliding) is
    the structure's, a *localised* one (a few nodes) the discretisation's. Eigenvalues are in
    the unknowns' mixed units (N/m for displacements, N·m/rad for joint angles). Each entry:
    ``eigenvalue``, ``participation`` (Σ|u_i|²)²/(n Σ|u_i|⁴) of the nodal displacement
    magnitudes (1: every node alike, ~1/n: one node), ``top_node``, ``top_node_groups`` (the
    material groups of the elements around it), ``top_node_in_contact`` (a contact candidate
    with t_N > 0), ``joint_fraction`` (share of the mode's norm on the joint coordinates).
    ``bench/diagnose_preload_modes.py`` prints them for a stored state (the shipped coarse ones
    have a localised negative mode at a soft-tissue contact node).
    """
    import scipy.sparse.linalg as spla
    chk = equilibrium_check(setup, state)          # same mesh, formulation, unknowns
    prob = setup.problem
    with _at_state(setup, state) as (ctl, z):
        _, Kz = ctl.residual_and_tangent(z, 1.0)
    n = Kz.shape[0] - 1
    Kq = sp.csr_matrix(Kz)[:n][:, :n]
    cond = _PressureCondensation(setup.pressure_blocks, n)
    Kc = cond.condense(Kq)[0].tocsc()
    vals, vecs = spla.eigsh(0.5 * (Kc + Kc.T), k=k, sigma=shift, which="LM")
    el_nodes = np.asarray(setup.basis.element_dofs).T
    groups = np.asarray(setup.mesh.element_group)
    cand = prob.contact.node_dofs[:, 0] // 3
    in_contact = set(cand[np.asarray(state.contact_normal_force_N) > 0].tolist()) \
        if len(state.contact_normal_force_N) == len(cand) else set()
    joint = np.zeros(n, dtype=bool)
    joint[setup.n_free:max(sl.stop for sl in setup.layout.values())] = True
    out = []
    for i in np.argsort(vals):
        v = np.zeros(n)
        v[cond.a] = vecs[:, i]
        u = np.asarray(setup.T[:setup.n_fe] @ v)
        un = np.linalg.norm(u.reshape(-1, 3), axis=1)
        top = int(np.argmax(un))
        near = np.flatnonzero((el_nodes == top).any(axis=1))
        out.append({
            "eigenvalue": float(vals[i]),
            "participation": float((un ** 2).sum() ** 2 / (len(un) * (un ** 4).sum() + 1e-300)),
            "top_node": top,
            "top_node_groups": sorted({setup.mesh.group_names[g] for g in groups[near]}),
            "top_node_in_contact": top in in_contact,
            "joint_fraction": float(np.linalg.norm(v[joint]) / np.linalg.norm(v)),
            "residual_N": chk["residual_N"]})
    return out


def equilibrium_check(setup: PreloadSetup, state: PreloadState) -> dict:
    """Re-evaluate the equilibrium of a stored state (a cache entry, or a reference state
    shipped with the tests) with the *current* code, mesh and parameters.

    Returns ``residual_N`` (|R_q(q) − s m|, the out-of-balance generalised force with the
    state's own friction history), ``force_scale_N`` (what the Newton tolerance is relative
    to), ``tolerance_N`` (the largest residual the setup's Newton accepts at that scale:
    converged, atol + rtol × scale, or a stagnated best iterate, stagnation_rtol × scale) and
    the recomputed ``grip_force_N``. A state from another mesh raises ValueError.
    (Newton's own energy-test acceptance is rtol × max(the step's first residual, the scale),
    recorded per step as ``force_tolerance`` in the state's history: after a predictor with a
    large residual it can exceed ``tolerance_N``. Measured on the tests' small mesh with its
    strict setup: a 2 N state accepted at |R| 4.2e-5 N against 2.2e-3 N, ``tolerance_N``
    3.0e-5 N. With the default stagnation acceptance ``tolerance_N`` is 1e-4 × the scale.)
    Does not change the setup's contact history.
    """
    mesh_hash = setup.mesh.content_hash() if hasattr(setup.mesh, "content_hash") else ""
    if state.mesh_hash and mesh_hash and state.mesh_hash != mesh_hash:
        raise ValueError(f"preload state is for mesh {state.mesh_hash}, not {mesh_hash}")
    if state.contact_nodes != setup.params.contact_nodes:
        raise ValueError(f"preload state has contact on {state.contact_nodes!r} nodes, the "
                         f"setup on {setup.params.contact_nodes!r}")
    if state.pressure_order != setup.params.pressure_order:
        raise ValueError(f"preload state was solved with pressure order {state.pressure_order}, "
                         f"the setup uses {setup.params.pressure_order}")
    if state.element != setup.params.element:
        raise ValueError(f"preload state was solved on {state.element!r} elements, the setup "
                         f"uses {setup.params.element!r}")
    n_q = setup.T.shape[1]
    if np.shape(state.q) != (n_q,):
        raise ValueError(f"preload state has {np.size(state.q)} unknowns, the setup {n_q}")
    with _at_state(setup, state) as (ctl, z):
        R = ctl.residual(z, 1.0)
        scale = ctl.force_scale(z, 1.0)
        st = setup.problem.contact_state(z[:-1], 1.0)
    fN = (st.normal_force[:, None] * st.normal).sum(axis=0)
    opts = setup.params.newton
    tol = opts.atol + opts.rtol * scale
    if opts.stagnation_rtol is not None:
        tol = max(tol, opts.stagnation_rtol * scale)
    return {"residual_N": float(np.linalg.norm(R[:-1])), "force_scale_N": float(scale),
            "tolerance_N": float(tol), "grip_force_N": float(np.linalg.norm(fN))}
