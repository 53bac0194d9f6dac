"""VTU files for ParaView: the deformed preloaded finger and the mode shapes at the
resonances (the paper's Figs. 4, 5, 7 and 8 as fields on the mesh). Each file is written to a
temporary name and moved into place, so a reader never sees a half-written file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fe_core.geometry import SEGMENTS


def _write_atomic(path: Path, m) -> Path:
    """meshio into a unique hidden temporary ``.vtu`` (meshio picks the format from the
    suffix), then moved into place with the umask's mode (``fe_core.atomic``)."""
    import meshio

    from fe_core.atomic import atomic_path
    with atomic_path(path, suffix=".vtu") as tmp:
        meshio.write(tmp, m)
    return Path(path)


def write_mesh_vtu(path: Path, mesh) -> Path:
    """The finger mesh as it is (``fingervib mesh``)."""
    from fe_core.mesh import to_meshio
    return _write_atomic(path, to_meshio(mesh))


def write_modes_vtu(path: Path, mesh, sweep, excitation_dir) -> Path:
    """Mode shapes at each segment's resonance and the location-dependent transmissibility
    (the paper's Figs. 7 and 8) as point data on the finger mesh, for ParaView."""
    from fe_core.mesh import to_meshio

    m = to_meshio(mesh)
    e = np.asarray(excitation_dir, complex)
    for i, s in enumerate(SEGMENTS):
        u = sweep.nodal_fields[i] @ e  # (N, 3) displacement per unit handle displacement
        m.point_data[f"T_at_{s}_resonance"] = np.linalg.norm(u, axis=1) / np.linalg.norm(e)
        m.point_data[f"mode_{s}_real"] = u.real
        m.point_data[f"mode_{s}_imag"] = u.imag
    return _write_atomic(path, m)


def write_preload_vtu(path: Path, mesh, state, log_strain_min=None) -> Path:
    """The deformed finger of a preloaded state: displacement and contact pressure per node
    (the mesh's vertices; P2 midpoints are in the PNG), minimum principal log strain per
    element (``log_strain_min`` if the caller has it already)."""
    from fe_core.mesh import to_meshio
    from fe_core.preload import element_min_principal_log_strain
    n = mesh.points.shape[0]
    u = np.asarray(state.displacement_m).reshape(-1, 3)[:n]  # P2 and CCR: vertex DOFs first = mesh nodes
    p = np.zeros(n)
    ids = np.asarray(state.contact_node_ids, int)
    vert = ids < n
    p[ids[vert]] = np.asarray(state.contact_pressure_Pa)[vert]
    m = to_meshio(mesh)
    m.point_data["displacement_m"] = u
    m.point_data["contact_pressure_Pa"] = p
    if log_strain_min is None:
        log_strain_min = element_min_principal_log_strain(mesh, state.displacement_m)
    m.cell_data["log_strain_min"] = [log_strain_min]
    return _write_atomic(path, m)
