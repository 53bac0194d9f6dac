"""Configuration: TOML → frozen, validated dataclasses (SI units; unit in every key name).

The embedded ``default.toml`` carries the paper's Tables 1 and 2; a user file is laid over it
key by key. Every rejection names the key, the value and the allowed range::

    ConfigError: materials.soft_distal.C10_Pa = -3.0 is out of range: must be in [0, 1e+09]
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

try:  # Python ≥ 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

from fingervib.errors import ConfigError
from fe_core.geometry import HCT_RADIUS_FRACTION_MAX, FingerGeometry, MeshSpec
from fe_core.materials import LinearElastic, MooneyRivlin
from fe_core.model import JointParams
from lumped.params import PalmArmParams, ShakerParams


GRIP_RANGE_N = (10.0, 60.0)

# Allowed ranges by key name: (low, high). Inclusive unless noted in EXCLUSIVE_LOW.
BOUNDS: dict[str, tuple[float, float]] = {
    "E_Pa": (1.0, 1e12),
    "nu": (-0.99, 0.4999),
    "density_kg_m3": (1.0, 30000.0),
    "alpha_per_s": (0.0, 1e5),
    "beta_s": (0.0, 1.0),
    "C10_Pa": (0.0, 1e9),
    "C01_Pa": (0.0, 1e9),
    "C11_Pa": (0.0, 1e9),
    "D1_per_Pa": (1e-15, 1.0),
    "D2_per_Pa": (1e-15, 1.0),
    "g": (0.0, 0.999),
    "tau_s": (1e-9, 1e6),
    "levels_N": GRIP_RANGE_N,
    "moment_ratio_dip_pip_mcp": (0.0, 1e3),
    "velocity_amplitude_m_per_s": (1e-9, 10.0),
    "phase_deg": (-360.0, 360.0),
    "direction": (-1.0, 1.0),
    "f_min_Hz": (0.01, 1e5),
    "f_max_Hz": (0.01, 1e5),
    # ≥ 10: over 10–5000 Hz a coarser log grid puts > 2× between neighbours and the peak
    # interpolation is a guess; 0, 1 or 2 points reported the grid edge as the resonance
    "n_points": (10, 100000),
    "workers": (0, 64),
    "rb_tolerance": (1e-10, 0.1),
    "length_m": (1e-3, 0.2),
    "h_m": (1e-4, 0.05),
    "core_circle_divisions": (3, 64),
    "order": (1, 2),
    "friction_coefficient": (0.0, 5.0),
    "mass_kg": (1e-4, 100.0),
    "link_half_angle_deg": (0.0, 90.0),
    "hct_radius_fraction": (0.0, HCT_RADIUS_FRACTION_MAX),
    "moving_mass_kg": (1e-4, 100.0),
    "force_factor_N_per_A": (1e-3, 1e4),
    "coil_resistance_ohm": (1e-4, 1e4),
    "coil_inductance_H": (0.0, 10.0),
}
# Keys whose lower bound is excluded (a zero would be unphysical).
EXCLUSIVE_LOW = {"E_Pa", "density_kg_m3", "mass_kg", "moving_mass_kg", "h_m", "tau_s",
                 "rb_tolerance"}
# Generic suffix rules for keys not listed: stiffnesses, dampings, lengths are ≥ 0.
SUFFIX_BOUNDS = {
    "_N_per_m": (0.0, 1e12), "_Ns_per_m": (0.0, 1e9), "_Nm_per_rad": (0.0, 1e6),
    "_Nms_per_rad": (0.0, 1e6), "_m": (0.0, 1.0), "_ohm": (0.0, 1e6), "_H": (0.0, 10.0),
}

LINEAR_GROUPS = ("bone", "nail", "hct_dip", "hct_pip", "hct_mcp", "cylinder")
HYPERELASTIC_GROUPS = ("soft_distal", "soft_middle", "soft_proximal", "covering")


@dataclass(frozen=True)
class GripConfig:
    levels_N: tuple[float, ...] = (15.0, 30.0, 50.0)
    moment_ratio_dip_pip_mcp: tuple[float, float, float] = (0.3, 1.0, 3.0)
    preload: bool = True  # true: linearise about the static grip (the paper); false: undeformed pose
    # soft-tissue pressure per element in the preload and its linearisation: "constant"
    # (P2–P0), "linear" (P2–P1disc) or "crouzeix_raviart" (linear discontinuous pressure on
    # P2 + face and cell bubbles, every solid; fe_core.solid_element); see fe_core.hyperelastic
    soft_tissue_pressure: Literal["constant", "linear", "crouzeix_raviart"] = "constant"
    # serve a grip level from fingervib/preload_states when a state of exactly this config,
    # preset, grip and mesh is shipped and is an equilibrium of the current code (it is
    # re-checked); false: always run the flexion ramp
    shipped_states: bool = True
    # a level not cached or shipped for this config: continue from the nearest stored state of
    # the same grip, preset and mesh in the changed parameters (fingervib.stages.continuation)
    # instead of ramping from rest; false: ramp
    continuation: bool = False


@dataclass(frozen=True)
class ExcitationConfig:
    velocity_amplitude_m_per_s: float = 0.010
    phase_deg: float = 0.0
    direction: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class FrequencyConfig:
    f_min_Hz: float = 10.0
    f_max_Hz: float = 5000.0
    n_points: int = 200


@dataclass(frozen=True)
class SolverConfig:
    backend: Literal["auto", "superlu", "pardiso"] = "auto"
    workers: int = 0   # sweep and ROM-batch processes; 0: one per core (at most 2)
    # how a sweep is computed: one factorisation per frequency, or a greedy reduced basis
    # (fe_core.reduced_basis) certified to rb_tolerance = estimated max |ΔT| / peak T
    method: Literal["direct", "reduced_basis"] = "reduced_basis"
    rb_tolerance: float = 5e-4
    # where the ROM's samples come from: "direct" (84 initial + 24 validation solves per level)
    # or "reduced_basis" (per-band reduced bases of the split finger, 8 fresh direct validation
    # solves per round); direct by default: the reduced bases' advantage was measured only on
    # a loaded machine (default.toml, bench/bench_rom_sampling.py)
    rom_sampling: Literal["direct", "reduced_basis"] = "direct"


@dataclass(frozen=True)
class ContactConfig:
    friction_coefficient: float = 0.3
    # skin nodes the preload's contact acts on: "p2" every node of the quadratic skin facets,
    # "vertices" the P1 vertices only, whose P2 midpoints sink through the covering
    # (fe_core.preload.SkinP2, skin_overclosure_m; default.toml)
    nodes: Literal["vertices", "p2"] = "p2"


@dataclass(frozen=True)
class MaterialsConfig:
    bone: LinearElastic
    nail: LinearElastic
    soft_distal: MooneyRivlin
    soft_middle: MooneyRivlin
    soft_proximal: MooneyRivlin
    hct_dip: LinearElastic
    hct_pip: LinearElastic
    hct_mcp: LinearElastic
    cylinder: LinearElastic
    covering: MooneyRivlin

    def as_dict(self) -> dict[str, LinearElastic | MooneyRivlin]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _preset(name: str) -> MeshSpec:
    from fe_core.mesh import MESH_PRESETS  # gmsh itself is imported only when meshing
    return MESH_PRESETS[name]


@dataclass(frozen=True)
class MeshPresets:
    coarse: MeshSpec = field(default_factory=lambda: _preset("coarse"))
    default: MeshSpec = field(default_factory=lambda: _preset("default"))
    fine: MeshSpec = field(default_factory=lambda: _preset("fine"))

    def get(self, name: str) -> MeshSpec:
        return getattr(self, name)


@dataclass(frozen=True)
class Config:
    materials: MaterialsConfig
    grip: GripConfig = GripConfig()
    excitation: ExcitationConfig = ExcitationConfig()
    frequency: FrequencyConfig = FrequencyConfig()
    solver: SolverConfig = SolverConfig()
    joints: JointParams = JointParams()  # Table 2 rotational spring-dashpots
    contact: ContactConfig = ContactConfig()
    palm_arm: PalmArmParams = PalmArmParams()
    shaker: ShakerParams = ShakerParams()
    geometry: FingerGeometry = FingerGeometry()
    mesh: MeshPresets = field(default_factory=MeshPresets)

    def __post_init__(self):
        if self.frequency.f_min_Hz >= self.frequency.f_max_Hz:
            raise ConfigError(
                f"frequency.f_min_Hz = {self.frequency.f_min_Hz} must be below "
                f"frequency.f_max_Hz = {self.frequency.f_max_Hz}")
        if not self.grip.levels_N:
            raise ConfigError("grip.levels_N is empty: give at least one level in [10, 60] N")
        if all(v == 0 for v in self.excitation.direction):
            raise ConfigError("excitation.direction = [0, 0, 0]: at least one component must be non-zero")
        if sum(self.grip.moment_ratio_dip_pip_mcp) <= 0:
            raise ConfigError("grip.moment_ratio_dip_pip_mcp must have a positive sum")


# ---------------------------------------------------------------------------------------------
# Generic, strict TOML → dataclass conversion


def check_value(key: str, value: Any, want_int: bool = False) -> float | int:
    """The rule of config key ``key`` (its BOUNDS), for a value given elsewhere (a CLI flag:
    ``--n-freq`` is checked as ``frequency.n_points``)."""
    return _check_number(key, value, want_int)


def _check_number(key: str, value: Any, want_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {value!r} has type {type(value).__name__}: expected a number")
    if want_int and not (isinstance(value, int) or float(value).is_integer()):
        raise ConfigError(f"{key} = {value!r} must be an integer")
    try:  # a TOML integer has no size limit: E_Pa = 10**400 raised a bare OverflowError
        float(value)
    except OverflowError:
        raise ConfigError(f"{key} = {str(value)[:12]}… ({len(str(value))} digits) is too large "
                          f"for a float") from None
    if not math.isfinite(value):
        raise ConfigError(f"{key} = {value!r} is not finite")
    name = key.rsplit(".", 1)[-1].split("[")[0]
    bounds = BOUNDS.get(name)
    if bounds is None:
        bounds = next((b for s, b in SUFFIX_BOUNDS.items() if name.endswith(s)), None)
    if bounds is not None:
        lo, hi = bounds
        low_ok = value > lo if name in EXCLUSIVE_LOW else value >= lo
        if not (low_ok and value <= hi):
            br = "(" if name in EXCLUSIVE_LOW else "["
            raise ConfigError(f"{key} = {value!r} is out of range: must be in {br}{lo:g}, {hi:g}]")
    return int(value) if want_int else float(value)


def _convert(key: str, value: Any, tp: Any) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {value!r}")
        return _build(tp, value, key)
    if origin is Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(key, value, args[0])
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{key} = {value!r} is not allowed: must be one of {list(get_args(tp))}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} = {value!r} must have {len(args)} entries")
        return tuple(_convert(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} must be true or false")
        return value
    if tp is float or tp is int:
        return _check_number(key, value, want_int=tp is int)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r} must be a string")
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")  # pragma: no cover - programming error


def _build(cls: type, data: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix or "top level"
        raise ConfigError(f"unknown key(s) {', '.join(unknown)} in [{where}]: allowed are "
                          f"{', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            value = data[name]
            if dataclasses.is_dataclass(hints[name]) and isinstance(value, dict):
                default = _field_default(f)
                if default is not None:  # a partial table: lay it over the field's default
                    value = _deep_merge(dataclasses.asdict(default), value)
            kwargs[name] = _convert(key, value, hints[name])
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key} is missing and has no default")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"[{prefix or 'top level'}]: {exc}") from exc


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def default_toml_text() -> str:
    return resources.files("fingervib").joinpath("default.toml").read_text(encoding="utf-8")


def config_from_dict(data: dict) -> Config:
    """Build a validated Config from a dict laid over the embedded defaults."""
    base = tomllib.loads(default_toml_text())
    return _build(Config, _deep_merge(base, data), "")


def load_config(path: str | Path | None = None) -> Config:
    """Load the embedded default, with the TOML file at ``path`` laid over it."""
    if path is None:
        return config_from_dict({})
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {p} is a directory, not a TOML file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {exc.start}: "
                          f"{exc.reason}); a TOML file is expected") from None
    except OSError as exc:
        raise ConfigError(f"config file {p} cannot be read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None
    return config_from_dict(data)


def check_grip_level(grip_N: float) -> float:
    """Validate a grip target given on the command line or as an FMU parameter."""
    ok = (isinstance(grip_N, (int, float)) and not isinstance(grip_N, bool)
          and math.isfinite(grip_N) and GRIP_RANGE_N[0] <= grip_N <= GRIP_RANGE_N[1])
    if not ok:
        raise ConfigError(f"grip = {grip_N!r} N is out of range: must be in "
                          f"[{GRIP_RANGE_N[0]:g}, {GRIP_RANGE_N[1]:g}] N")
    return float(grip_N)
