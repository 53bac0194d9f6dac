"""LTI state-space blocks as native C FMI 2.0 co-simulation FMUs (``native/statespace.c``).

Why: the rig around the finger (the palm/arm mass block of ``lumped.palm_arm``, the triaxial
shaker of ``lumped.shaker``, the sine excitation: coil voltages, or a prescribed handle motion)
as FMUs, so that another engine (libcosim, through the SSP of ``fmu_src.ssp``) runs the
whole rig with no Python. The C code steps ``x' = A x + B u, y = C x + D u`` by the exact
zero-order hold (the discretisation ``fmu_src.stepper.zoh`` / python-control's ``c2d(..., 'zoh')``
compute), so a block behaves as ``fingervib.cosim.ZohBlock`` with the same held inputs. The binary is the
same for every model (the matrices are data: ``resources/statespace.bin``), so it is compiled
once per platform and process.

Binaries: this platform's and, where MinGW-w64 is on PATH, win64's, compiled from the same
``statespace.c`` (``platforms.select_targets``; a missing cross compiler is one line on stderr).

ModelStructure: an output depends on exactly the inputs of its non-zero ``D`` row (a constant
factor: ``dependenciesKind="constant"``); in initialization mode the outputs are ``C x0 + D u``,
so the same dependencies hold there.
"""
from __future__ import annotations

import hashlib
import math
import struct
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree.ElementTree import SubElement, tostring

import numpy as np

from .native_fmu import (ZIP_EXEC_MODE, fmi2_cosimulation, fmi2_model_description_root,
                         fmi2_sources, fmi_headers_dir, log_categories, zip_put)
from .platforms import NativeBuildError, compile_c, select_targets
from .variables import UNBOUNDED, _BASE_UNITS, _QUANTITY

#: units of the rig's electrical signals (the finger's variables use mechanical ones only)
_UNIT_QUANTITY = {**_QUANTITY, "V": "ElectricPotential", "A": "ElectricCurrent"}
_UNIT_BASE = {**_BASE_UNITS, "V": {"kg": "1", "m": "2", "s": "-3", "A": "-1"}, "A": {"A": "1"}}

HERE = Path(__file__).resolve().parent
C_SOURCE = HERE / "native" / "statespace.c"
DATA_FILE = "statespace.bin"
DATA_MAGIC = b"FVSSFMU1"


@dataclass(frozen=True)
class Signal:
    name: str
    unit: str
    description: str


def statespace_data(A, B, C, D, x0=None) -> tuple[bytes, str]:
    """(data file bytes, GUID = a hash of the model data) in the format of ``statespace.c``."""
    A, B, C, D = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C, D))
    n, m, p = A.shape[0], B.shape[1] if B.size else 0, C.shape[0]
    B, D = B.reshape(n, m), D.reshape(p, m)
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(n)
    body = struct.pack("<3i", n, m, p) + b"".join(
        np.ascontiguousarray(M, dtype="<f8").tobytes() for M in (A, B, C.reshape(p, n), D, x0))
    guid = str(uuid.uuid5(uuid.NAMESPACE_URL, "fingervib-statespace:" + hashlib.sha256(body).hexdigest()))
    return DATA_MAGIC + guid.encode().ljust(48, b"\0") + body, guid


def _real(sig: Signal, extra: dict) -> dict:
    attrs = {}
    if sig.unit in _UNIT_QUANTITY:
        attrs["quantity"] = _UNIT_QUANTITY[sig.unit]
    if sig.unit:
        attrs["unit"] = sig.unit
    attrs.update(min=repr(-UNBOUNDED), max=repr(UNBOUNDED), nominal="1.0")
    attrs.update(extra)
    return attrs


def model_description(model_name: str, identifier: str, guid: str, description: str,
                      inputs: list[Signal], outputs: list[Signal], D) -> bytes:
    D = np.asarray(D, dtype=float).reshape(len(outputs), len(inputs))
    root = fmi2_model_description_root(model_name, guid, description, "fmu_src.statespace_fmu")
    fmi2_cosimulation(root, identifier, C_SOURCE.name, fmu_state=False)
    ud = SubElement(root, "UnitDefinitions")
    for u in sorted({s.unit for s in inputs + outputs if s.unit}):
        el = SubElement(ud, "Unit", name=u)
        if u in _UNIT_BASE:
            SubElement(el, "BaseUnit", _UNIT_BASE[u])
    log_categories(root)
    mv = SubElement(root, "ModelVariables")
    for vr, s in enumerate(inputs):
        sv = SubElement(mv, "ScalarVariable", name=s.name, valueReference=str(vr), description=s.description,
                        causality="input", variability="continuous")
        SubElement(sv, "Real", _real(s, {"start": "0.0"}))
    for k, s in enumerate(outputs):
        sv = SubElement(mv, "ScalarVariable", name=s.name, valueReference=str(len(inputs) + k),
                        description=s.description, causality="output", variability="continuous",
                        initial="calculated")
        SubElement(sv, "Real", _real(s, {}))
    ms = SubElement(root, "ModelStructure")
    outs, inits = SubElement(ms, "Outputs"), SubElement(ms, "InitialUnknowns")
    for k in range(len(outputs)):
        deps = [j + 1 for j in range(len(inputs)) if D[k, j] != 0.0]  # 1-based indices
        attrs = {"index": str(len(inputs) + k + 1), "dependencies": " ".join(map(str, deps)),
                 "dependenciesKind": " ".join(["constant"] * len(deps))}
        SubElement(outs, "Unknown", attrs)
        SubElement(inits, "Unknown", attrs)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


_LIBRARIES: dict[tuple, bytes] = {}


def _library(target, cc: str) -> bytes:
    """``statespace.c`` compiled for ``target`` with ``cc``, once per process: the model is data
    (``resources/statespace.bin``), so every state-space FMU of a platform has the same binary
    (a stepped sine builds one source FMU per frequency)."""
    key = (target.name, cc, hashlib.sha256(C_SOURCE.read_bytes()).hexdigest())
    if key not in _LIBRARIES:
        with tempfile.TemporaryDirectory(prefix="statespace_lib_") as tmp:
            lib = Path(tmp) / f"statespace{target.suffix}"
            # a failure or warning is a NativeBuildError: warnings are bugs in this source too
            compile_c(C_SOURCE, lib, cc, [fmi_headers_dir()], (), target)
            _LIBRARIES[key] = lib.read_bytes()
    return _LIBRARIES[key]


def build_statespace_fmu(out, identifier: str, A, B, C, D, inputs: list[Signal], outputs: list[Signal],
                         description: str, x0=None, cc: str | None = None, platforms=None) -> Path:
    """Write ``out/<identifier>.fmu`` for the state-space model and return its path: this
    platform's binary (compiler ``cc``, default ``c_compiler``) and those of ``platforms``
    (``platforms.select_targets``: None adds every cross target whose compiler is found)."""
    data, guid = statespace_data(A, B, C, D, x0)
    md = model_description(identifier, identifier, guid, description, inputs, outputs, D)
    targets = select_targets(platforms)
    cc = cc or targets[0][1]
    if cc is None:
        raise NativeBuildError("no C compiler (gcc or cc) found: install gcc to build the state-space FMUs")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fmu = out / f"{identifier}.fmu"
    libs = [(f"binaries/{target.name}/{identifier}{target.suffix}",
             _library(target, cc if i == 0 else tcc)) for i, (target, tcc) in enumerate(targets)
            if target.fmi2]  # FMI 2.0 only: no aarch64 folder (platforms.TARGETS)
    part = fmu.with_name(fmu.name + ".part")
    with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
        zip_put(z, "modelDescription.xml", md)
        for name, blob in libs:
            zip_put(z, name, blob, ZIP_EXEC_MODE)
        zip_put(z, f"resources/{DATA_FILE}", data)
        for name, src in fmi2_sources(C_SOURCE):
            zip_put(z, name, src)
    part.replace(fmu)
    return fmu


# ----------------------------------------------------------------------------------------------
# The rig's blocks
# ----------------------------------------------------------------------------------------------
PALM_IDENTIFIER = "PalmArm"
SINE_IDENTIFIER = "HandleSine"
SHAKER_IDENTIFIER = "Shaker"
DRIVE_IDENTIFIER = "ShakerDrive"
_UNITS = {"mcp_force": "N", "handle_disp": "m", "handle_vel": "m/s", "palm_disp": "m",
          "palm_vel": "m/s", "palm_acc": "m/s2", "palm_force_on_handle": "N", "handle_acc": "m/s2",
          "shaker_voltage": "V", "handle_ext_force": "N", "coil_current": "A"}
_FRAME = "global frame: z = handle axis, +y = dorsal side up"


def _signal(name: str, what: str, where: str = "lumped.palm_arm") -> Signal:
    unit = _UNITS[name.rsplit("_", 1)[0]]
    return Signal(name, unit, f"{what} along global {name[-1]} [{unit}] ({_FRAME}; {where})")


def build_palm_arm_fmu(out, matrices, input_names, output_names, platforms=None) -> Path:
    """``PalmArm.fmu`` from the palm/arm block's state space: ``matrices`` = (A, B, C, D) and
    its signal names, as ``lumped.palm_arm.palm_arm_matrices`` / ``PALM_INPUTS`` /
    ``PALM_OUTPUTS`` give them (the caller passes them: fmu_src is bundled into FMUs and
    imports nothing of the project); ``palm_acc_*`` has feedthrough from ``mcp_force_*`` and the
    handle motion."""
    A, B, C, D = matrices
    what = {"mcp_force": "force of the finger's MCP joint on the palm mass",
            "handle_disp": "absolute handle displacement", "handle_vel": "absolute handle velocity",
            "palm_disp": "absolute palm displacement", "palm_vel": "absolute palm velocity",
            "palm_acc": "absolute palm acceleration (= the finger's mcp_acc)",
            "palm_force_on_handle": "force of the palm's handle links on the handle"}
    sig = lambda n: _signal(n, what[n.rsplit("_", 1)[0]])  # noqa: E731
    return build_statespace_fmu(out, PALM_IDENTIFIER, A, B, C, D, [sig(n) for n in input_names],
                                [sig(n) for n in output_names],
                                "Palm/forearm lumped mass at the MCP joint (lumped.palm_arm), exact ZOH",
                                platforms=platforms)


def build_shaker_fmu(out, matrices, input_names, output_names, platforms=None) -> Path:
    """``Shaker.fmu``: the triaxial electrodynamic shaker carrying the handle
    (``lumped.shaker.triaxial_shaker_block``: ``matrices`` = its (A, B, C, D), signal names its
    input and output labels, passed by the caller as for the palm). Voltage in, handle motion
    out; ``handle_ext_force_*`` is every other force on the handle (in the rig: the palm's);
    ``handle_acc_*`` has feedthrough 1/m from it, displacement and velocity none."""
    A, B, C, D = matrices
    what = {"shaker_voltage": "coil voltage of the shaker that moves the handle",
            "handle_ext_force": "external force on the handle (the palm links' force in the rig)",
            "handle_disp": "absolute handle displacement", "handle_vel": "absolute handle velocity",
            "handle_acc": "absolute handle acceleration (the finger's handle_acc)",
            "coil_current": "coil current of the shaker"}
    sig = lambda n: _signal(n, what[n.rsplit("_", 1)[0]], "lumped.shaker")  # noqa: E731
    return build_statespace_fmu(out, SHAKER_IDENTIFIER, A, B, C, D, [sig(n) for n in input_names],
                                [sig(n) for n in output_names],
                                "Triaxial electrodynamic shaker with the handle (lumped.shaker), "
                                "exact ZOH", platforms=platforms)


def sine_signals_matrices(freq_hz: float, phasors, dt: float):
    """(A, B, C, D, x0) of signals Re(P_j e^{iwt}) (``phasors`` P, one per output) as an
    autonomous LTI system whose outputs at t_k are their averages over [t_k, t_k + dt] (what a
    fixed-step master holds over the step that starts there): states (cos wt, sin wt),
    x0 = (1, 0); a signal averaged is Re(P a e^{iwt}), a = (e^{iw dt} - 1)/(iw dt), so its row
    of C is (Re(P a), -Im(P a)). ``dt`` must be the co-simulation's communication step."""
    w = 2.0 * math.pi * float(freq_hz)
    avg = (np.exp(1j * w * dt) - 1.0) / (1j * w * dt)
    P = np.asarray(phasors, dtype=complex).ravel() * avg
    A = np.array([[0.0, -w], [w, 0.0]])
    C = np.column_stack([P.real, -P.imag])
    return A, np.zeros((2, 0)), C, np.zeros((P.size, 0)), np.array([1.0, 0.0])


def sine_source_matrices(freq_hz: float, acc_phasor, dt: float):
    """(A, B, C, D, x0, names) of the handle sine of ``fingervib.cosim.SineHandle(freq_hz,
    acc_phasor)``: acceleration, velocity and displacement (``sine_signals_matrices``)."""
    w = 2.0 * math.pi * float(freq_hz)
    acc = np.asarray(acc_phasor, dtype=complex).reshape(3)
    phasors = np.concatenate([acc, acc / (1j * w), -acc / w ** 2])
    names = [f"handle_{q}_{a}" for q in ("acc", "vel", "disp") for a in "xyz"]
    return (*sine_signals_matrices(freq_hz, phasors, dt), names)


def _sine_fmu(out, identifier, freq_hz, phasors, names, what, dt, platforms):
    A, B, C, D, x0 = sine_signals_matrices(freq_hz, phasors, dt)
    outs = [Signal(n, _UNITS[n.rsplit("_", 1)[0]],
                   f"{what(n)} along global {n[-1]} [{_UNITS[n.rsplit('_', 1)[0]]}], averaged over "
                   f"the communication step of {dt:g} s that starts at this time (sine at "
                   f"{freq_hz:g} Hz; {_FRAME})") for n in names]
    return build_statespace_fmu(out, identifier, A, B, C, D, [], outs,
                                f"{what(names[0]).capitalize()} etc.: sine at {freq_hz:g} Hz, outputs "
                                f"are step averages for communication step {dt:g} s", x0=x0,
                                platforms=platforms)


def build_sine_source_fmu(out, freq_hz: float, acc_phasor, dt: float, platforms=None) -> Path:
    """``HandleSine.fmu``: the handle's sinusoidal motion (``sine_source_matrices``)."""
    *_, names = sine_source_matrices(freq_hz, acc_phasor, dt)
    w = 2.0 * math.pi * float(freq_hz)
    acc = np.asarray(acc_phasor, dtype=complex).reshape(3)
    return _sine_fmu(out, SINE_IDENTIFIER, freq_hz, np.concatenate([acc, acc / (1j * w), -acc / w ** 2]),
                     names, lambda n: f"handle {n.split('_')[1]}", dt, platforms)


def build_shaker_drive_fmu(out, freq_hz: float, voltage_phasors, dt: float, platforms=None) -> Path:
    """``ShakerDrive.fmu``: the excitation, coil voltages Re(V_a e^{iwt}) of the three shakers
    (``voltage_phasors`` (3,) V, e.g. ``lumped.shaker.drive_phasors``), held as step averages."""
    names = [f"shaker_voltage_{a}" for a in "xyz"]
    return _sine_fmu(out, DRIVE_IDENTIFIER, freq_hz, np.asarray(voltage_phasors, complex).reshape(3),
                     names, lambda n: "shaker coil voltage", dt, platforms)
