"""Build ``FingerFE_native.fmu``: the ROM stack as an FMI 2.0 co-simulation FMU in plain C.

The C source ``fmu_src/native/fingerfe_native.c`` implements the same model, variables and
behaviour as the pythonfmu slave (``fmu_src/stepper.GripStepper``: exact zero-order hold with
exact integrators of the integrated inputs, convex output blend between grip levels, NaN/Inf
and bad step sizes rejected with fmi2Discard and the state unchanged, state get/set and
serialisation). It needs no Python at run time, so it loads in any FMI 2.0 tool, and a step
costs what the arithmetic costs.

What this module does (``build_native_fmu``):

1. brings every level's A into block-diagonal form with small blocks: the connected
   components of A's sparsity graph, states permuted so each block is contiguous (an exact
   similarity transform). The vector-fitted finger ROMs are already real modal form (1x1 and
   2x2 blocks). A level whose largest block exceeds ``MAX_BLOCK`` states is brought to real
   modal form through its eigenvectors, if their condition number allows (``MAX_MODAL_COND``);
   otherwise the build stops: the C code exponentiates each block densely;
2. writes the data file ``resources/fingerfe_native.bin`` (format below);
3. writes ``modelDescription.xml`` with the pythonfmu slave's variables (names, order, value
   references, causality, variability, units, InitialUnknowns);
4. compiles the C source with gcc for this platform and zips the FMU. The C source and the FMI
   headers go into ``sources/`` as well, so the FMU can be compiled for another platform.

Data file (little endian): ``b"FVNATIV1"``; 48-byte NUL-padded GUID; int32 k, m_rom, m_ext, p,
r, i_dyn (index of ``grip_force_dyn_N`` in the outputs or -1); int32 ext_rom[m_ext] (ROM input
index of each external input); int32 tri[r][3] (ROM input indices of each integrated triple's
acc, vel, disp); int32 tri_ext[r] (external index of each triple's acc); float64 grips[k]; then
per level: int32 n, nblk, bsize[nblk]; float64 blocks (row major, concatenated), B (n x m_rom),
C (p x n), D (p x m_rom), all row major. Nothing follows.

This module imports numpy, scipy and the standard library only (no FE, no pythonfmu).
"""
from __future__ import annotations

import hashlib
import shutil
import struct
import subprocess
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, tostring

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph

from .romdata import RomStack

HERE = Path(__file__).resolve().parent
C_SOURCE = HERE / "native" / "fingerfe_native.c"
MODEL_IDENTIFIER = "FingerFE_native"
DATA_FILE = "fingerfe_native.bin"
DATA_MAGIC = b"FVNATIV1"
MAX_BLOCK = 64          # must match MAX_BLOCK in the C source
MAX_MODAL_COND = 1e8    # eigenvector condition number accepted for a modal transform
DEFAULT_GRIP_N = 30.0   # as the pythonfmu slave
CFLAGS = ("-O3", "-std=c99", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wno-unused-parameter")

_BASE_UNITS = {"m/s2": {"m": "1", "s": "-2"}, "N": {"kg": "1", "m": "1", "s": "-2"},
               "m/s": {"m": "1", "s": "-1"}, "m": {"m": "1"}}


class NativeBuildError(RuntimeError):
    """The native FMU cannot be built (no compiler, a level not block-diagonalisable, ...)."""


# ----------------------------------------------------------------------------------------------
# Block-diagonal form
# ----------------------------------------------------------------------------------------------
def block_diagonal_form(A, B, C, max_block: int = MAX_BLOCK):
    """(A', B', C', block_sizes) with A' = T⁻¹ A T block diagonal, B' = T⁻¹ B, C' = C T.

    T is a permutation (exact) when A's sparsity graph has components of at most ``max_block``
    states; otherwise T holds the real modal basis (eigenvectors; complex pairs as 2x2 blocks
    [[σ, ω], [-ω, σ]]), accepted when cond(T) <= MAX_MODAL_COND.
    """
    A, B, C = (np.asarray(M, dtype=float) for M in (A, B, C))
    n = A.shape[0]
    graph = scipy.sparse.csr_matrix((A != 0) | (A.T != 0))
    ncomp, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    # order the components by their first state, states within a component kept in order
    first = np.full(ncomp, n)
    for i, lab in enumerate(label):
        first[lab] = min(first[lab], i)
    rank = np.argsort(np.argsort(first))
    perm = np.lexsort((np.arange(n), rank[label]))
    sizes = np.bincount(rank[label], minlength=ncomp)
    if sizes.max() <= max_block:
        return A[np.ix_(perm, perm)], B[perm], C[:, perm], [int(s) for s in sizes]
    lam, V = scipy.linalg.eig(A)
    # real modal basis: for each pair keep (Re v, Im v); A T = T Λ_real
    order = np.argsort(np.abs(lam.imag) > 0, kind="stable")
    cols, blocks, used = [], [], np.zeros(n, bool)
    for i in order:
        if used[i]:
            continue
        used[i] = True
        if abs(lam[i].imag) <= 1e-12 * max(1.0, abs(lam[i])):
            cols.append(V[:, i].real)
            blocks.append(1)
        else:
            j = int(np.argmin(np.where(used, np.inf, np.abs(lam - lam[i].conj()))))
            used[j] = True
            v = V[:, i] if lam[i].imag > 0 else V[:, j]
            cols += [v.real, v.imag]
            blocks.append(2)
    T = np.column_stack(cols)
    cond = np.linalg.cond(T)
    if not np.isfinite(cond) or cond > MAX_MODAL_COND:
        raise NativeBuildError(
            f"a block of {sizes.max()} coupled states exceeds {max_block}, and its modal basis is "
            f"ill-conditioned (cond = {cond:.3g} > {MAX_MODAL_COND:g}); use the pythonfmu FMU")
    Tinv = np.linalg.inv(T)
    Am = Tinv @ A @ T
    # keep only the block-diagonal part; what is dropped must be round-off
    mask = np.zeros((n, n), bool)
    o = 0
    for s in blocks:
        mask[o:o + s, o:o + s] = True
        o += s
    off = np.abs(Am[~mask]).max(initial=0.0)
    if off > 1e-8 * np.abs(Am).max():
        raise NativeBuildError(f"modal transform left off-block entries of {off:.3g}")
    Am[~mask] = 0.0
    return Am, Tinv @ B, C @ T, blocks


# ----------------------------------------------------------------------------------------------
# Data file
# ----------------------------------------------------------------------------------------------
def native_data(stack: RomStack) -> tuple[bytes, str]:
    """(file bytes, GUID) of the data file for ``stack`` (module docstring). The GUID is a hash of
    the model data, so the same stack always gives the same FMU identity."""
    names = list(stack.input_names)
    ext = list(stack.external_inputs)
    ext_rom = [names.index(e) for e in ext]
    tri = [[names.index(a), names.index(v), names.index(d)] for a, v, d in stack.integrated_inputs]
    tri_ext = [ext.index(a) for a, _, _ in stack.integrated_inputs]
    p = len(stack.output_names)
    i_dyn = stack.output_names.index("grip_force_dyn_N") if "grip_force_dyn_N" in stack.output_names else -1
    body = bytearray()
    i32 = lambda *v: struct.pack(f"<{len(v)}i", *v)  # noqa: E731
    f64 = lambda a: np.ascontiguousarray(a, dtype="<f8").tobytes()  # noqa: E731
    body += i32(stack.n_levels, len(names), len(ext), p, len(tri), i_dyn)
    body += i32(*ext_rom) + i32(*[i for t in tri for i in t]) + i32(*tri_ext)
    body += f64(stack.grip_levels_N)
    for i in range(stack.n_levels):
        A, B, C, D = stack.level(i)
        Ab, Bb, Cb, sizes = block_diagonal_form(A, B, C)
        body += i32(A.shape[0], len(sizes), *sizes)
        o = 0
        for s in sizes:
            body += f64(Ab[o:o + s, o:o + s])
            o += s
        body += f64(Bb) + f64(Cb) + f64(D)
    guid = str(uuid.uuid5(uuid.NAMESPACE_URL, "fingervib-native:" + hashlib.sha256(bytes(body)).hexdigest()))
    header = DATA_MAGIC + guid.encode("ascii").ljust(48, b"\0")
    return bytes(header + body), guid


# ----------------------------------------------------------------------------------------------
# Model description
# ----------------------------------------------------------------------------------------------
def model_description(stack: RomStack, guid: str) -> bytes:
    """modelDescription.xml with the pythonfmu slave's variables (same names, order, vrs)."""
    lo, hi = stack.grip_range_N
    grip0 = min(max(DEFAULT_GRIP_N, lo), hi)
    root = Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": "FingerFE", "guid": guid,
        "description": ("Linearised FE finger gripping a vibrating handle: reduced LTI models per "
                        "static grip level, exact zero-order-hold stepping (native C)"),
        "author": "fingervib", "generationTool": "fingervib fmu_src.native_fmu",
        "variableNamingConvention": "structured", "numberOfEventIndicators": "0"})
    cs = SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": "true", "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true",
        "providesDirectionalDerivative": "false"})
    src = SubElement(cs, "SourceFiles")
    SubElement(src, "File", name="fingerfe_native.c")
    variables = []  # (name, causality, variability, initial, start, unit, description)
    for name, unit in zip(stack.external_inputs, stack.external_input_units):
        variables.append((name, "input", "continuous", None, "0", unit,
                          f"input {name} held over the communication step"))
    variables.append(("grip_force_N_static", "parameter", "fixed", None, repr(float(grip0)), "N",
                      "static grip force selecting the ROM; computed levels "
                      + ", ".join(f"{g:g}" for g in stack.grip_levels_N) + " N"))
    for name, unit in zip(stack.output_names, stack.output_units):
        variables.append((name, "output", "continuous", "calculated", None, unit, f"ROM output {name}"))
    if "grip_force_dyn_N" in stack.output_names:
        variables.append(("grip_force_N", "output", "continuous", "calculated", None, "N",
                          "total grip force = static + dynamic part"))
    units = sorted({v[5] for v in variables if v[5]})
    ud = SubElement(root, "UnitDefinitions")
    for u in units:
        el = SubElement(ud, "Unit", name=u)
        if u in _BASE_UNITS:
            SubElement(el, "BaseUnit", _BASE_UNITS[u])
    cats = SubElement(root, "LogCategories")
    SubElement(cats, "Category", name="logStatusError", description="Rejected steps and calls")
    SubElement(root, "DefaultExperiment", startTime="0.0", stopTime="0.1", stepSize="5e-05")
    mv = SubElement(root, "ModelVariables")
    for vr, (name, caus, var, init, start, unit, desc) in enumerate(variables):
        attrs = {"name": name, "valueReference": str(vr), "description": desc,
                 "causality": caus, "variability": var}
        if init:
            attrs["initial"] = init
        sv = SubElement(mv, "ScalarVariable", attrs)
        real = {}
        if start is not None:
            real["start"] = start
        if unit:
            real["unit"] = unit
        SubElement(sv, "Real", real)
    ms = SubElement(root, "ModelStructure")
    outs = SubElement(ms, "Outputs")
    inits = SubElement(ms, "InitialUnknowns")
    for i, v in enumerate(variables):
        if v[1] == "output":
            SubElement(outs, "Unknown", index=str(i + 1))
            SubElement(inits, "Unknown", index=str(i + 1))
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


# ----------------------------------------------------------------------------------------------
# Compile and zip
# ----------------------------------------------------------------------------------------------
def fmi_headers_dir() -> Path:
    """The FMI 2.0 headers shipped with fmpy (``fmpy/c-code``)."""
    import fmpy
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / "fmi2Functions.h").is_file():
        raise NativeBuildError(f"FMI 2 headers not found in {d}")
    return d


def platform_folder() -> str:
    from fmpy import platform
    return platform


def c_compiler() -> str | None:
    """Path of the C compiler the native builds use (gcc, else cc), or None."""
    return shutil.which("gcc") or shutil.which("cc")


def compile_library(out_dir: Path, cc: str | None = None) -> Path:
    """Compile the C source into ``out_dir/<identifier>.<so|dylib|dll>`` and return the path."""
    cc = cc or c_compiler()
    if cc is None:
        raise NativeBuildError("no C compiler (gcc or cc) found: install gcc to build the native FMU, "
                               "or use the pythonfmu FMU (build_fmu.py without --native)")
    plat = platform_folder()
    ext = {"linux": ".so", "darwin": ".dylib", "win": ".dll"}
    suffix = next((e for k, e in ext.items() if plat.startswith(k)), ".so")
    lib = out_dir / f"{MODEL_IDENTIFIER}{suffix}"
    cmd = [cc, *CFLAGS, "-I", str(fmi_headers_dir()), str(C_SOURCE), "-o", str(lib), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise NativeBuildError(f"compiling {C_SOURCE.name} failed:\n{' '.join(cmd)}\n{r.stderr}")
    if r.stderr.strip():  # warnings are bugs in this source: surface them
        raise NativeBuildError(f"compiler warnings in {C_SOURCE.name}:\n{r.stderr}")
    return lib


def build_native_fmu(stack: RomStack, out: str | Path, cc: str | None = None) -> Path:
    """Write ``out/FingerFE_native.fmu`` for ``stack`` and return its path (see module docstring)."""
    data, guid = native_data(stack)
    md = model_description(stack, guid)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fmu = out / f"{MODEL_IDENTIFIER}.fmu"
    with tempfile.TemporaryDirectory(prefix="fingerfe_native_") as tmp:
        lib = compile_library(Path(tmp), cc)
        part = fmu.with_name(fmu.name + ".part")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("modelDescription.xml", md)
            z.write(lib, f"binaries/{platform_folder()}/{lib.name}")
            z.writestr(f"resources/{DATA_FILE}", data)
            z.write(C_SOURCE, f"sources/{C_SOURCE.name}")
            for h in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
                z.write(fmi_headers_dir() / h, f"sources/{h}")
        part.replace(fmu)  # a reader never sees a half-written FMU
    return fmu
