"""The preload's inputs: what a preloaded state depends on, its cache key and file name, and
the fe_core setup it solves (shared by ``stages.preload`` and ``stages.continuation``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fingervib.cache import StageCache, stage_key
from fingervib.config import Config
from fingervib.labels import grip_label
from fingervib.stages.mesh import fe_params

#: grip.soft_tissue_pressure → PreloadParams (pressure_order, element). The value is part of
#: the cache key (``preload_inputs``), so a "crouzeix_raviart" request never meets a P2 state
#: (shipped or cached), whose DOF layout it could not even read
SOFT_TISSUE = {"constant": (0, "p2"), "linear": (1, "p2"), "crouzeix_raviart": (1, "ccr")}
PRESSURE_ORDER = {k: v[0] for k, v in SOFT_TISSUE.items()}


def preload_inputs(config: Config) -> dict:
    """What a preload state depends on besides the mesh and the grip target: materials,
    joints, palm/arm, contact and the moment ratio — not the grip levels asked for, the
    frequency grid, the excitation or the solver (so changing those reuses the states)."""
    from fe_core.preload import PRELOAD_CODE_VERSION
    return {"code": PRELOAD_CODE_VERSION,
            "materials": dataclasses.asdict(config.materials),
            "joints": dataclasses.asdict(config.joints),
            "palm_arm": dataclasses.asdict(config.palm_arm),
            "contact": dataclasses.asdict(config.contact),
            "moment_ratio": [float(x) for x in config.grip.moment_ratio_dip_pip_mcp],
            "soft_tissue_pressure": config.grip.soft_tissue_pressure}


@dataclass(frozen=True)
class PreloadInput:
    """Everything a preloaded state depends on; :meth:`key` is its cache key and the name of
    its shipped file (so it must not change for the same inputs: the shipped states are named
    by it)."""
    inputs: dict            # :func:`preload_inputs`
    preset: str
    grip_N: float
    mesh_hash: str

    def key(self) -> str:
        return stage_key("preload", self.inputs, self.preset, self.grip_N, self.mesh_hash)


def preload_path(config: Config, mesh, preset: str, grip_N: float, cache: StageCache):
    key = PreloadInput(preload_inputs(config), preset, float(grip_N), mesh.content_hash()).key()
    return cache.root / "preload" / f"preload_{grip_label(grip_N)}N_{key}.npz"


def preload_setup(config: Config, mesh, contact=None):
    """``fe_core.preload.PreloadSetup`` of the config's materials, joints, palm/arm, contact
    and grip parameters on ``mesh`` (what every preload of this config solves); ``contact``
    (``fe_core.model.CoveringSpringParams``) replaces the config's covering springs (a
    measurement's variant, e.g. ``bench/bench_covering_layer.py``)."""
    from fe_core.preload import PreloadParams, build_preload
    materials, palm, joints, config_contact = fe_params(config)
    contact = config_contact if contact is None else contact
    params = PreloadParams(moment_ratio=tuple(config.grip.moment_ratio_dip_pip_mcp),
                           friction_coefficient=config.contact.friction_coefficient,
                           backend=config.solver.backend,
                           pressure_order=SOFT_TISSUE[config.grip.soft_tissue_pressure][0],
                           element=SOFT_TISSUE[config.grip.soft_tissue_pressure][1],
                           contact_nodes=config.contact.nodes)
    return build_preload(mesh, materials, palm, joints, contact, params)


def record_inputs(source: dict, config: Config, preset: str, grip_N: float, mesh) -> dict:
    """``source`` (a ``*.source.json`` record) with what the state was computed from."""
    return dict(source, inputs=preload_inputs(config), preset=preset, grip_N=float(grip_N),
                mesh_hash=mesh.content_hash())


#: a computed state may be re-accepted at up to this multiple of the residual it was saved
#: with (Newton's energy test can accept a step above ``tolerance_N``, equilibrium_check's
#: docstring); a changed law moves the residual by orders of magnitude more
RESIDUAL_SLACK = 1.5


def equilibrium_accepted(chk: dict, source: dict, grip_N: float) -> tuple[bool, float, float]:
    """Whether a stored state's ``fe_core.preload.equilibrium_check`` ``chk`` makes it an
    equilibrium of the installed code: the residual within Newton's acceptance or
    ``RESIDUAL_SLACK`` × the residual it was computed with (``source``, its ``*.source.json``),
    the grip within the root search's tolerance. Returns (accepted, residual bound, grip rtol)."""
    from fe_core.preload import PreloadParams
    bound = max(chk["tolerance_N"], source.get("computed_residual_N", 0.0) * RESIDUAL_SLACK)
    rtol = PreloadParams().grip_rtol
    ok = chk["residual_N"] <= bound and abs(chk["grip_force_N"] / float(grip_N) - 1.0) <= rtol
    return ok, bound, rtol
