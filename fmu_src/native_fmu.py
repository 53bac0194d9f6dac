"""Build ``FingerFE_native.fmu``: the ROM stack as an FMI 2.0 co-simulation FMU in plain C, or
with ``fmi_version=3`` ``FingerFE_native_fmi3.fmu``, the same model as an FMI 3.0 co-simulation FMU.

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
3. writes ``modelDescription.xml`` with the pythonfmu slave's variables (``fmu_src.variables``:
   names, order, value references, attributes, ModelStructure dependencies);
4. compiles the C source with gcc for this platform against the standard FMI 2.0 headers next to
   it and zips the FMU with regular-file modes. The C source, the header ``native/fv_common.h``
   it shares with ``native/statespace.c`` and the FMI headers go into ``sources/`` as well, so
   the FMU can be compiled for another platform.
5. cross-compiles the same source for the other platforms of ``platforms.TARGETS`` whose compiler is on
   PATH (``platforms``): win64 with Debian's MinGW-w64 GCC (``x86_64-w64-mingw32-gcc``,
   ``apt-get install gcc-mingw-w64-x86-64``) into ``binaries/win64/`` (FMI 3:
   ``binaries/x86_64-windows/``). The C code needs no BLAS or LAPACK (its products and matrix
   exponential are plain loops) and nothing of POSIX on Windows (``_aligned_malloc``, ``/C:/``
   resource URIs), so the DLL is the same source with the same flags, libgcc linked statically:
   it imports only KERNEL32.dll and msvcrt.dll, present on every Windows. Why MinGW and not zig
   (``ziglang`` on PyPI): it is GCC 12.2 like the linux64 build, so both binaries run the same
   optimiser on the same source and give the same floating-point results (tests compare them
   under Wine), and it is a ~25 s apt install (56 MB, gcc-mingw-w64-x86-64-win32); darwin and linux aarch64 come
   from zig's clang instead (``platforms.TARGETS``), asked for by name. A missing cross compiler never fails the build: that platform is left out with
   a one-line message naming the compiler.

FMI 3.0 (``fmi_version=3``): ``native/fingerfe_native3.c`` includes ``fingerfe_native.c`` (its
fmi2* functions renamed internal by FMI2_FUNCTION_PREFIX) and maps the FMI 3.0 API onto it, so
both FMUs run the same stepping core and the same checks. Same data file (the GUID is the
instantiation token), an FMI 3.0 modelDescription (Float64 variables with the same value
references plus the independent ``time``, ``<Output>``/``<InitialUnknown>`` with the same exact
dependencies, by value reference), ``binaries/<arch-os>/`` (FMI 3 platform tuple) and
``sources/buildDescription.xml``.

Data file (little endian): ``b"FVNATIV1"``; 48-byte NUL-padded GUID; int32 k, m_rom, m_ext, p,
r, i_dyn (index of ``grip_force_dyn_N`` in the outputs or -1); int32 ext_rom[m_ext] (ROM input
index of each external input); int32 tri[r][3] (ROM input indices of each integrated triple's
acc, vel, disp); int32 tri_ext[r] (external index of each triple's acc); float64 grips[k]; then
per level: int32 n, nblk, bsize[nblk]; float64 blocks (row major, concatenated), B (n x m_rom),
C (p x n), D (p x m_rom), all row major. Nothing follows.

This module imports numpy, scipy and the standard library only (no FE, no pythonfmu).
"""
from __future__ import annotations

import contextlib
import hashlib
import struct
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, tostring

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph

from .platforms import (NativeBuildError, Target, _say_once, compile_c, host_target,
                        platform_folder, select_targets, target_compiler)
from .romdata import RomStack
from .variables import fmu_variables, model_structure, real_attributes, unit_definitions

HERE = Path(__file__).resolve().parent
C_SOURCE = HERE / "native" / "fingerfe_native.c"
#: The header of C both native FMUs share (static functions: each FMU stays one compilation
#: unit); in every native FMU's ``sources/``, not in ``<SourceFiles>`` (a header is no unit).
C_COMMON = HERE / "native" / "fv_common.h"
MODEL_IDENTIFIER = "FingerFE_native"
DATA_FILE = "fingerfe_native.bin"
DATA_MAGIC = b"FVNATIV1"
MAX_BLOCK = 64          # must match MAX_BLOCK in the C source
MAX_MODAL_COND = 1e8    # eigenvector condition number accepted for a modal transform

#: The standard FMI 2.0 headers, unmodified (the Modelica Association's 2.0.1 release, as shipped
#: by fmu-manipulation-toolbox), next to the C source. fmpy's copies (fmpy/c-code) are not used:
#: their fmi2Functions.h defines fmi2FullName(name) as name, so FMI2_FUNCTION_PREFIX does nothing
#: and tools that compile several source FMUs together get clashing symbols.
FMI2_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
#: The standard FMI 3.0 headers, unmodified (the 2024 release shipped by fmu-manipulation-toolbox;
#: fmpy's older copies declare two callback types with ``()`` instead of ``(void)``).
FMI3_HEADERS = ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")
C_SOURCE3 = HERE / "native" / "fingerfe_native3.c"
FMU3_NAME = "FingerFE_native_fmi3.fmu"
# Unix modes of the zip entries (high 16 bits of external_attr, file-type bits included): without
# them unzip creates 0600 files, and an FMU unpacked by one user cannot be read by another.
ZIP_FILE_MODE = 0o100644
ZIP_EXEC_MODE = 0o100755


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
def fmi2_model_description_root(model_name: str, guid: str, description: str, tool: str) -> Element:
    """The ``fmiModelDescription`` element of an FMI 2.0 native FMU (``tool``: the writing module)."""
    return Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": model_name, "guid": guid, "description": description,
        "author": "fingervib", "generationTool": f"fingervib {tool}",
        "variableNamingConvention": "structured", "numberOfEventIndicators": "0"})


def fmi2_cosimulation(root: Element, identifier: str, source: str, fmu_state: bool) -> Element:
    """The FMI 2.0 ``CoSimulation`` element of a native FMU, its one compilation unit ``source``
    as ``SourceFiles`` (headers ship in ``sources/`` unlisted); ``fmu_state``: the C code can
    get, set and serialise its state."""
    state = "true" if fmu_state else "false"
    cs = SubElement(root, "CoSimulation", {
        "modelIdentifier": identifier, "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": "true", "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": state, "canSerializeFMUstate": state,
        "providesDirectionalDerivative": "false"})
    SubElement(SubElement(cs, "SourceFiles"), "File", name=source)
    return cs


def log_categories(root: Element) -> Element:
    """``LogCategories``: the categories the native C code logs under (rejected steps are
    Discard, refused calls Error); FMI 2.0 and 3.0 alike."""
    cats = SubElement(root, "LogCategories")
    SubElement(cats, "Category", name="logStatusDiscard", description="Rejected steps (state unchanged)")
    SubElement(cats, "Category", name="logStatusError", description="Refused calls and bad data")
    return cats


def _variable_attributes(vr: int, v) -> dict:
    """name, value reference, description, causality, variability (and initial) of variable ``v``."""
    attrs = {"name": v.name, "valueReference": str(vr), "description": v.description,
             "causality": v.causality, "variability": v.variability}
    if v.initial:
        attrs["initial"] = v.initial
    return attrs


def model_description(stack: RomStack, guid: str) -> bytes:
    """modelDescription.xml with the pythonfmu slave's variables (``fmu_src.variables``: same
    names, order, value references, attributes and ModelStructure)."""
    variables = fmu_variables(stack)
    root = fmi2_model_description_root(
        "FingerFE", guid, "Linearised FE finger gripping a vibrating handle: reduced LTI models per "
        "static grip level, exact zero-order-hold stepping (native C, no Python needed)",
        "fmu_src.native_fmu")
    fmi2_cosimulation(root, MODEL_IDENTIFIER, C_SOURCE.name, fmu_state=True)
    root.append(unit_definitions(variables))
    log_categories(root)
    SubElement(root, "DefaultExperiment", startTime="0.0", stopTime="0.1", stepSize="5e-05")
    mv = SubElement(root, "ModelVariables")
    for vr, v in enumerate(variables):
        sv = SubElement(mv, "ScalarVariable", _variable_attributes(vr, v))
        SubElement(sv, "Real", real_attributes(v))
    root.append(model_structure(variables))
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


def model_description_fmi3(stack: RomStack, token: str) -> bytes:
    """The FMI 3.0 modelDescription.xml: the variables of :func:`model_description` (same names,
    value references, attributes, descriptions) as Float64, the independent variable ``time``
    after them (FMI 3 requires one; the C wrapper serves it), and the same ModelStructure with
    FMI 3's value-reference form (``fmu_src.variables.model_structure``: no output depends
    directly on an input; in initialization mode only ``grip_force_N`` depends, with a constant
    factor, on the static grip)."""
    variables = fmu_variables(stack)
    root = Element("fmiModelDescription", {
        "fmiVersion": "3.0", "modelName": "FingerFE", "instantiationToken": token,
        "description": ("Linearised FE finger gripping a vibrating handle: reduced LTI models per "
                        "static grip level, exact zero-order-hold stepping (native C, FMI 3.0, no "
                        "Python needed)"),
        "author": "fingervib", "generationTool": "fingervib fmu_src.native_fmu",
        "variableNamingConvention": "structured"})
    SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "needsExecutionTool": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canGetAndSetFMUState": "true",
        "canSerializeFMUState": "true", "providesDirectionalDerivatives": "false",
        "providesAdjointDerivatives": "false", "providesPerElementDependencies": "false",
        "canHandleVariableCommunicationStepSize": "true", "maxOutputDerivativeOrder": "0",
        "providesIntermediateUpdate": "false", "mightReturnEarlyFromDoStep": "false",
        "canReturnEarlyAfterIntermediateUpdate": "false", "hasEventMode": "false",
        "providesEvaluateDiscreteStates": "false"})
    units = unit_definitions(variables)
    SubElement(SubElement(units, "Unit", name="s"), "BaseUnit", s="1")  # of `time`
    root.append(units)
    log_categories(root)
    SubElement(root, "DefaultExperiment", startTime="0.0", stopTime="0.1", stepSize="5e-05")
    mv = SubElement(root, "ModelVariables")
    for vr, v in enumerate(variables):
        SubElement(mv, "Float64", {**_variable_attributes(vr, v), **real_attributes(v)})
    SubElement(mv, "Float64", {
        "name": "time", "valueReference": str(len(variables)), "causality": "independent",
        "variability": "continuous", "quantity": "Time", "unit": "s",
        "description": "simulation time [s] of the last communication point"})
    # the FMI 2 structure (1-based indices = value reference + 1) rewritten with value references
    ms = SubElement(root, "ModelStructure")
    ms2 = model_structure(variables)
    for tag2, tag3 in (("Outputs", "Output"), ("InitialUnknowns", "InitialUnknown")):
        for u in ms2.find(tag2):
            attrs = {"valueReference": str(int(u.get("index")) - 1)}
            deps = u.get("dependencies", "").split()
            attrs["dependencies"] = " ".join(str(int(d) - 1) for d in deps)
            if deps:
                attrs["dependenciesKind"] = u.get("dependenciesKind")
            SubElement(ms, tag3, attrs)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


def build_description() -> bytes:
    """``sources/buildDescription.xml`` (FMI 3.0): the one translation unit to compile."""
    root = Element("fmiBuildDescription", fmiVersion="3.0")
    bc = SubElement(root, "BuildConfiguration", modelIdentifier=MODEL_IDENTIFIER)
    fs = SubElement(bc, "SourceFileSet", language="C99")
    SubElement(fs, "SourceFile", name=C_SOURCE3.name)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


# ----------------------------------------------------------------------------------------------
# Compile and zip
# ----------------------------------------------------------------------------------------------
def fmi_headers_dir() -> Path:
    """The directory of the standard FMI 2.0 headers (``FMI2_HEADERS``), shipped with fmu_src
    unmodified (``native/vendor/fmi2``: third-party text, kept apart from our sources)."""
    d = HERE / "native" / "vendor" / "fmi2"
    missing = [h for h in FMI2_HEADERS if not (d / h).is_file()]
    if missing:
        raise NativeBuildError(f"FMI 2 headers {missing} not found in {d}")
    return d


def fmi3_headers_dir() -> Path:
    """The directory of the standard FMI 3.0 headers (``FMI3_HEADERS``, ``native/vendor/fmi3``)."""
    d = HERE / "native" / "vendor" / "fmi3"
    missing = [h for h in FMI3_HEADERS if not (d / h).is_file()]
    if missing:
        raise NativeBuildError(f"FMI 3 headers {missing} not found in {d}")
    return d


def compile_library(out_dir: Path, cc: str | None = None, fmi_version: int = 2,
                    target: Target | None = None) -> Path:
    """Compile the C source (FMI 2, or the FMI 3 wrapper) for ``target`` (default: this
    platform) into ``out_dir/<identifier>.<so|dylib|dll>`` and return the path."""
    target = target or host_target()
    cc = cc or target_compiler(target)
    if cc is None:
        if target.name != platform_folder():
            raise NativeBuildError(f"no {target.name} cross compiler ({target.compilers[0]}): "
                                   f"{target.install}")
        raise NativeBuildError("no C compiler (gcc or cc) found: install gcc to build the native FMU, "
                               "or use the pythonfmu FMU (build_fmu.py without --native)")
    lib = out_dir / f"{MODEL_IDENTIFIER}{target.suffix}"
    if fmi_version == 3:
        # hidden by default: only the fmi3* functions (FMI3_Export) leave the library, not the
        # wrapped fmi2 ones (on Windows only the dllexport ones are exported anyway); one
        # architecture per FMI 3 folder (darwin64's first triple: x86_64-darwin)
        return compile_c(C_SOURCE3, lib, cc, [fmi_headers_dir(), fmi3_headers_dir()],
                         ["-fvisibility=hidden"], target, list(target.zig[:1]))
    return compile_c(C_SOURCE, lib, cc, [fmi_headers_dir()], (), target)


def fmi2_sources(c_source: Path) -> list[tuple[str, bytes]]:
    """The ``sources/`` entries of an FMI 2.0 native FMU built from ``c_source``: the source, the
    shared header it includes (``C_COMMON``) and the standard FMI 2.0 headers."""
    files = [c_source, C_COMMON] + [fmi_headers_dir() / h for h in FMI2_HEADERS]
    return [(f"sources/{f.name}", f.read_bytes()) for f in files]


@contextlib.contextmanager
def partial_file(path: Path):
    """A hidden ``.NAME.part`` beside ``path`` for the caller to write, moved onto ``path`` when
    the block ends without error and removed otherwise: a reader never sees a half-written FMU,
    and an interrupted build leaves nothing. Its mode is ``open()``'s (0666 & ~umask)."""
    part = path.with_name(f".{path.name}.part")
    try:
        yield part
        part.replace(path)
    except BaseException:
        part.unlink(missing_ok=True)
        raise


def zip_put(z: zipfile.ZipFile, name: str, data: bytes, mode: int = ZIP_FILE_MODE) -> None:
    """Write ``data`` as entry ``name`` of ``z`` with Unix file ``mode`` (file-type bits included)
    and a fixed date, so that the FMU's bytes depend on its content only."""
    info = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
    info.create_system = 3  # Unix: extractors apply external_attr as file modes
    info.external_attr = mode << 16
    info.compress_type = zipfile.ZIP_DEFLATED
    z.writestr(info, data)


def build_native_fmu(stack: RomStack, out: str | Path, cc: str | None = None, fmi_version: int = 2,
                     platforms=None) -> Path:
    """Write ``out/FingerFE_native.fmu`` (FMI 2.0) or with ``fmi_version=3``
    ``out/FingerFE_native_fmi3.fmu`` (FMI 3.0) for ``stack`` and return its path (see module
    docstring). ``cc``: this platform's compiler; ``platforms``: the cross targets to add
    (:func:`select_targets`; None: those whose compiler is found)."""
    if fmi_version not in (2, 3):
        raise NativeBuildError(f"FMI version {fmi_version!r}: 2 or 3")
    targets = select_targets(platforms)
    data, guid = native_data(stack)
    md = model_description(stack, guid) if fmi_version == 2 else model_description_fmi3(stack, guid)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fmu = out / (f"{MODEL_IDENTIFIER}.fmu" if fmi_version == 2 else FMU3_NAME)
    with tempfile.TemporaryDirectory(prefix="fingerfe_native_") as tmp:
        libs = []
        for i, (target, tcc) in enumerate(targets):
            if fmi_version == 2 and not target.fmi2:
                _say_once(f"native FMU: no {target.name} binary in the FMI 2 FMU (FMI 2.0 has no "
                          f"platform folder for it; the FMI 3 FMU carries it: --fmi3)")
                continue
            d = Path(tmp) / target.name
            d.mkdir()
            lib = compile_library(d, cc if i == 0 and cc else tcc, fmi_version, target)
            folder = target.fmi3 if fmi_version == 3 else target.name
            libs.append((f"binaries/{folder}/{lib.name}", lib.read_bytes()))
        with partial_file(fmu) as part, zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            def put(name, data, mode=ZIP_FILE_MODE):
                zip_put(z, name, data, mode)

            put("modelDescription.xml", md)
            for name, blob in libs:
                put(name, blob, ZIP_EXEC_MODE)
            put(f"resources/{DATA_FILE}", data)
            for name, src in fmi2_sources(C_SOURCE):
                put(name, src)
            if fmi_version == 3:  # the wrapper includes fingerfe_native.c and both header sets
                put(f"sources/{C_SOURCE3.name}", C_SOURCE3.read_bytes())
                put("sources/buildDescription.xml", build_description())
                for h in FMI3_HEADERS:
                    put(f"sources/{h}", (fmi3_headers_dir() / h).read_bytes())
    return fmu
