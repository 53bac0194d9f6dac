"""ROM-stack data contract between the FE reduction (``fe_core.rom``) and the FMU (``fmu_src``).

A *ROM stack* is a set of continuous-time, strictly proper LTI models

    x' = A_i x + B_i u,      y = C_i x          (D_i = 0)

one per static grip level ``grip_levels_N[i]`` (the FE model linearised about the preloaded
state reached at that grip). All models of a stack share the input and output signals; their
state dimensions may differ.

File format (``.npz``, written by :func:`save_rom_stack`, read by :func:`load_rom_stack`;
no pickled objects, so ``np.load(..., allow_pickle=False)`` reads it):

=====================  ===================  ===========================================================
key                    shape / dtype        meaning
=====================  ===================  ===========================================================
``format``             () str               ``"fingervib-rom-stack"``
``format_version``     () int               ``1``
``A``                  (k, n, n) float64    state matrices, zero-padded to ``n = max(n_states)``
``B``                  (k, n, m) float64    input matrices (padded rows are 0)
``C``                  (k, p, n) float64    output matrices (padded columns are 0)
``D``                  (k, p, m) float64    feedthrough; must be exactly 0 (strictly proper)
``n_states``           (k,) int64           true state dimension of each level; only the leading
                                            ``n_states[i]`` rows/columns of level ``i`` are used
``grip_levels_N``      (k,) float64         static grip force of each level [N], strictly increasing
``input_names``        (m,) str             e.g. ``handle_acc_x`` ... ``mcp_acc_z``
``input_units``        (m,) str             SI unit of each input, e.g. ``m/s2``
``output_names``       (p,) str             e.g. ``distal_acc_x`` ... ``grip_force_dyn_N``
``output_units``       (p,) str             SI unit of each output, e.g. ``m/s2``, ``N``
``provenance_json``    () str               JSON object: what the stack was computed from (config
                                            hash, mesh, solver, fit errors, versions, ...)
``integrated_inputs``  (r, 3) str           optional (format_version 2): ``[acc, vel, disp]`` input
                                            name triples; the stepper integrates the external input
                                            ``acc`` exactly to ``vel`` and ``disp`` (see below)
=====================  ===================  ===========================================================

Integrated inputs (format_version 2). Forces per unit acceleration behave like k/s² and c/s at
DC, which no stable LTI model represents. A stack may therefore list ``integrated_inputs``: for
each triple the stepper keeps the exact integrator states v̇ = a, u̇ = v (zero initial
conditions, exact for a held input) and feeds ``vel``/``disp`` to the stored ROM, which stays
asymptotically stable. Only the inputs that are not a ``vel``/``disp`` of a triple are external
(the FMU's inputs). ``D`` may then be non-zero, but only in the columns of integrated
``vel``/``disp`` inputs (they are states of the stepper): the FMU stays strictly proper.

Signals (SI units; the FMU exposes exactly the names found in the file, so the input list is
data-driven):

- inputs: ``handle_acc_x/y/z`` (m/s2, handle acceleration, global frame) and, when the palm/arm
  is a separate block, ``mcp_acc_x/y/z`` (m/s2, acceleration of the MCP attachment);
- outputs: ``distal_acc_x/y/z``, ``middle_acc_x/y/z``, ``proximal_acc_x/y/z`` (m/s2, absolute
  acceleration of each segment's output point), ``grip_force_dyn_N`` (N, dynamic part of the
  contact force; the FMU adds the static grip), ``mcp_force_x/y/z`` (N, force the finger exerts
  on the MCP attachment).

Why strictly proper: a feedthrough D would make an output depend on the input of the same
communication step, which creates an algebraic loop when the MCP force/motion is exchanged with a
palm/arm block in co-simulation.

Why stable models only: the FMU interpolates between neighbouring levels by a convex combination
of their outputs (see ``fmu_src.stepper``), which is stable exactly when each level is.

This module imports only numpy and the standard library because it is bundled into the FMU.
"""
from __future__ import annotations

import json
import os
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

FORMAT = "fingervib-rom-stack"
FORMAT_VERSION = 1
FORMAT_VERSION_INTEGRATED = 2  # written when integrated_inputs are present

#: Canonical signal names and units (a stack may use a subset of the inputs, e.g. no MCP inputs
#: when the palm/arm is part of the FE model itself).
HANDLE_INPUTS = ("handle_acc_x", "handle_acc_y", "handle_acc_z")
MCP_INPUTS = ("mcp_acc_x", "mcp_acc_y", "mcp_acc_z")
SEGMENT_OUTPUTS = tuple(f"{seg}_acc_{ax}" for seg in ("distal", "middle", "proximal") for ax in "xyz")
GRIP_DYN_OUTPUT = "grip_force_dyn_N"
MCP_FORCE_OUTPUTS = ("mcp_force_x", "mcp_force_y", "mcp_force_z")
DEFAULT_UNITS = {
    **{n: "m/s2" for n in HANDLE_INPUTS + MCP_INPUTS + SEGMENT_OUTPUTS},
    GRIP_DYN_OUTPUT: "N",
    **{n: "N" for n in MCP_FORCE_OUTPUTS},
}

def default_rom_path() -> Path:
    """Where ``fingervib run`` stores the finger's ROM stack (``build_fmu.py`` looks here).

    ``<cache>/rom/finger_rom_stack.npz`` with ``<cache>`` = ``$FINGERVIB_CACHE`` or
    ``~/.cache/fingervib``: the same rule as ``fingervib.cache.default_cache_dir`` (repeated
    here because fmu_src must not depend on the application package).
    """
    import os

    env = os.environ.get("FINGERVIB_CACHE")
    base = Path(env) if env else Path.home() / ".cache" / "fingervib"
    return base / "rom" / "finger_rom_stack.npz"


_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class RomDataError(ValueError):
    """The ROM stack violates the contract above."""


@dataclass(frozen=True)
class RomStack:
    """A validated ROM stack held in memory (per-level arrays, not padded)."""

    A: tuple[np.ndarray, ...]
    B: tuple[np.ndarray, ...]
    C: tuple[np.ndarray, ...]
    grip_levels_N: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    provenance: Mapping[str, Any] = field(default_factory=dict)
    D: tuple[np.ndarray, ...] | None = None  # None: all zero
    integrated_inputs: tuple[tuple[str, str, str], ...] = ()

    @property
    def derived_inputs(self) -> tuple[str, ...]:
        """ROM inputs computed by the stepper's integrators (vel, disp of each triple)."""
        return tuple(n for _, v, d in self.integrated_inputs for n in (v, d))

    @property
    def external_inputs(self) -> tuple[str, ...]:
        """The inputs a user (the FMU) provides: every ROM input that is not derived."""
        der = set(self.derived_inputs)
        return tuple(n for n in self.input_names if n not in der)

    @property
    def external_input_units(self) -> tuple[str, ...]:
        der = set(self.derived_inputs)
        return tuple(u for n, u in zip(self.input_names, self.input_units) if n not in der)

    @property
    def n_levels(self) -> int:
        return len(self.A)

    @property
    def grip_range_N(self) -> tuple[float, float]:
        return float(self.grip_levels_N[0]), float(self.grip_levels_N[-1])

    def level(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) of level ``i`` (D is zero unless integrated inputs are used)."""
        C = self.C[i]
        D = self.D[i] if self.D is not None else np.zeros((C.shape[0], self.B[i].shape[1]))
        return self.A[i], self.B[i], C, D


def _check_names(names: Sequence[str], what: str) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    for n in names:
        if not _NAME_RE.match(n):
            raise RomDataError(f"{what} name {n!r} is not an identifier (FMI variable names are built from it)")
    if len(set(names)) != len(names):
        raise RomDataError(f"duplicate {what} names: {names}")
    return names


def validate(
    A: Sequence[np.ndarray],
    B: Sequence[np.ndarray],
    C: Sequence[np.ndarray],
    D: Sequence[np.ndarray] | None,
    grip_levels_N: Sequence[float],
    input_names: Sequence[str],
    output_names: Sequence[str],
    input_units: Sequence[str] | None = None,
    output_units: Sequence[str] | None = None,
    provenance: Mapping[str, Any] | None = None,
    integrated_inputs: Sequence[Sequence[str]] = (),
) -> RomStack:
    """Check every rule of the contract and return the in-memory :class:`RomStack`."""
    k = len(A)
    if k == 0 or len(B) != k or len(C) != k or (D is not None and len(D) != k):
        raise RomDataError("A, B, C (and D) must hold the same number (>= 1) of levels")
    grips = np.asarray(grip_levels_N, dtype=float).reshape(-1)
    if grips.shape != (k,):
        raise RomDataError(f"grip_levels_N has {grips.size} entries for {k} levels")
    if not np.all(np.isfinite(grips)) or np.any(grips < 0):
        raise RomDataError(f"grip levels must be finite and >= 0: {grips}")
    if np.any(np.diff(grips) <= 0):
        raise RomDataError(f"grip levels must be strictly increasing: {grips}")
    inputs = _check_names(input_names, "input")
    outputs = _check_names(output_names, "output")
    m, p = len(inputs), len(outputs)
    in_units = tuple(input_units) if input_units is not None else tuple(DEFAULT_UNITS.get(n, "") for n in inputs)
    out_units = tuple(output_units) if output_units is not None else tuple(DEFAULT_UNITS.get(n, "") for n in outputs)
    if len(in_units) != m or len(out_units) != p:
        raise RomDataError("one unit per input and per output is required")
    triples = tuple(tuple(str(x) for x in t) for t in integrated_inputs)
    derived = set()
    for t in triples:
        if len(t) != 3 or any(x not in inputs for x in t):
            raise RomDataError(f"integrated input {t} must be 3 input names (acc, vel, disp)")
        if t[0] in derived or t[1] in derived or t[2] in derived or len(set(t)) != 3:
            raise RomDataError(f"integrated input {t} reuses a derived input")
        derived.update(t[1:])
    if any(t[0] in derived for t in triples):
        raise RomDataError("an integrated input's acceleration must be an external input")
    free_cols = np.array([n in derived for n in inputs], dtype=bool)
    As, Bs, Cs, Ds = [], [], [], []
    for i in range(k):
        a = np.array(A[i], dtype=float, copy=True)
        b = np.array(B[i], dtype=float, copy=True)
        c = np.array(C[i], dtype=float, copy=True)
        n = a.shape[0]
        if a.shape != (n, n) or b.shape != (n, m) or c.shape != (p, n) or n == 0:
            raise RomDataError(
                f"level {i}: shapes A{a.shape} B{b.shape} C{c.shape} do not fit n={n}, m={m}, p={p}")
        if D is not None:
            d = np.asarray(D[i], dtype=float)
            if d.shape != (p, m):
                raise RomDataError(f"level {i}: D has shape {d.shape}, expected {(p, m)}")
            if np.any(d[:, ~free_cols] != 0):
                raise RomDataError(
                    f"level {i}: D is not zero; the ROM must be strictly proper (no algebraic loop)"
                    + (" in its external inputs" if triples else ""))
            d = np.array(d, dtype=float, copy=True)
            if not np.all(np.isfinite(d)):
                raise RomDataError(f"level {i}: D has non-finite entries")
            d.setflags(write=False)
            Ds.append(d)
        for name, arr in (("A", a), ("B", b), ("C", c)):
            if not np.all(np.isfinite(arr)):
                raise RomDataError(f"level {i}: {name} has non-finite entries")
        eig = np.linalg.eigvals(a)
        if np.max(eig.real) >= 0:
            raise RomDataError(
                f"level {i} (grip {grips[i]} N) is not asymptotically stable: max Re(eig) = {np.max(eig.real):.3g}")
        for arr in (a, b, c):
            arr.setflags(write=False)
        As.append(a), Bs.append(b), Cs.append(c)
    grips = grips.copy()
    grips.setflags(write=False)
    return RomStack(tuple(As), tuple(Bs), tuple(Cs), grips, inputs, outputs, in_units, out_units,
                    dict(provenance or {}), D=tuple(Ds) if (Ds and triples) else None,
                    integrated_inputs=triples)


def save_rom_stack(
    path: str | Path,
    A: Sequence[np.ndarray],
    B: Sequence[np.ndarray],
    C: Sequence[np.ndarray],
    grip_levels_N: Sequence[float],
    input_names: Sequence[str],
    output_names: Sequence[str],
    *,
    D: Sequence[np.ndarray] | None = None,
    input_units: Sequence[str] | None = None,
    output_units: Sequence[str] | None = None,
    provenance: Mapping[str, Any] | None = None,
    integrated_inputs: Sequence[Sequence[str]] = (),
) -> Path:
    """Validate and write a ROM stack; ``A[i]`` etc. may have different state sizes per level.

    Units default to :data:`DEFAULT_UNITS` for the canonical names. ``provenance`` must be
    JSON-serialisable. The file is written to a temporary name and renamed, so a reader never
    sees a half-written stack. Returns the path written.
    """
    stack = validate(A, B, C, D, grip_levels_N, input_names, output_names, input_units,
                     output_units, provenance, integrated_inputs)
    prov_json = json.dumps(dict(stack.provenance), sort_keys=True)  # fails early if not JSON-able
    k, m, p = stack.n_levels, len(stack.input_names), len(stack.output_names)
    n_states = np.array([a.shape[0] for a in stack.A], dtype=np.int64)
    n = int(n_states.max())
    Ap = np.zeros((k, n, n))
    Bp = np.zeros((k, n, m))
    Cp = np.zeros((k, p, n))
    Dp = np.zeros((k, p, m))
    for i, ni in enumerate(n_states):
        Ap[i, :ni, :ni] = stack.A[i]
        Bp[i, :ni] = stack.B[i]
        Cp[i, :, :ni] = stack.C[i]
        Dp[i] = stack.level(i)[3]
    extra = {}
    if stack.integrated_inputs:
        extra["integrated_inputs"] = np.array(stack.integrated_inputs, dtype=str).reshape(-1, 3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(
        format=np.array(FORMAT),
        format_version=np.array(FORMAT_VERSION_INTEGRATED if stack.integrated_inputs else FORMAT_VERSION),
        A=Ap, B=Bp, C=Cp, D=Dp, **extra,
        n_states=n_states,
        grip_levels_N=np.asarray(stack.grip_levels_N, dtype=float),
        input_names=np.array(stack.input_names, dtype=str),
        input_units=np.array(stack.input_units, dtype=str),
        output_names=np.array(stack.output_names, dtype=str),
        output_units=np.array(stack.output_units, dtype=str),
        provenance_json=np.array(prov_json),
    )
    # a hidden name of this write only (two writers of one stack never share it), the umask's
    # mode like every file the project writes (fe_core.atomic's rule; this package is bundled
    # into the FMU and imports no other), removed if the write fails, moved into place whole
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_rom_stack(path: str | Path) -> RomStack:
    """Read and validate a stack written by :func:`save_rom_stack`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {key: z[key] for key in z.files}
    except (OSError, ValueError) as exc:
        raise RomDataError(f"cannot read ROM stack {path}: {exc}") from exc
    missing = {"A", "B", "C", "D", "n_states", "grip_levels_N", "input_names", "output_names"} - set(data)
    if missing:
        raise RomDataError(f"{path}: missing keys {sorted(missing)}")
    if str(data.get("format", FORMAT)) != FORMAT:
        raise RomDataError(f"{path}: format {data['format']!r} is not {FORMAT!r}")
    version = int(data.get("format_version", FORMAT_VERSION))
    if version not in (FORMAT_VERSION, FORMAT_VERSION_INTEGRATED):
        raise RomDataError(f"{path}: format_version {version} is not supported (expected "
                           f"{FORMAT_VERSION} or {FORMAT_VERSION_INTEGRATED})")
    if version == FORMAT_VERSION and "integrated_inputs" in data:
        raise RomDataError(f"{path}: integrated_inputs need format_version {FORMAT_VERSION_INTEGRATED}")
    n_states = np.asarray(data["n_states"], dtype=np.int64)
    k = n_states.size
    for key in ("A", "B", "C", "D"):
        if data[key].ndim != 3 or data[key].shape[0] != k:
            raise RomDataError(f"{path}: {key} must have shape (k={k}, ., .), got {data[key].shape}")
    n = data["A"].shape[1]
    if np.any(n_states < 1) or np.any(n_states > n):
        raise RomDataError(f"{path}: n_states {n_states} outside 1..{n}")
    A = [data["A"][i, :ni, :ni] for i, ni in enumerate(n_states)]
    B = [data["B"][i, :ni, :] for i, ni in enumerate(n_states)]
    C = [data["C"][i, :, :ni] for i, ni in enumerate(n_states)]
    for i, ni in enumerate(n_states):  # padding must be inert, otherwise n_states is wrong
        if (np.any(data["A"][i, ni:, :]) or np.any(data["A"][i, :, ni:]) or np.any(data["B"][i, ni:, :])
                or np.any(data["C"][i, :, ni:])):
            raise RomDataError(f"{path}: level {i} has non-zero entries beyond n_states={ni}")
    prov = json.loads(str(data["provenance_json"])) if "provenance_json" in data else {}
    return validate(
        A, B, C, list(data["D"]), data["grip_levels_N"],
        [str(s) for s in data["input_names"]], [str(s) for s in data["output_names"]],
        [str(s) for s in data["input_units"]] if "input_units" in data else None,
        [str(s) for s in data["output_units"]] if "output_units" in data else None,
        prov,
        [[str(x) for x in t] for t in data["integrated_inputs"]] if "integrated_inputs" in data else (),
    )
