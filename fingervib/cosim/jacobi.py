"""The Jacobi coupling of ``fingervib.cosim``: a fixed-step master in which every connection is
exchanged once per step with the values at the step's start, as libcosim's fixed-step
algorithm (and so an SSP of ``fmu_src.ssp`` run by libcosim) does.

Why a second coupling: the default master (``master.simulate``) holds the palm's signals at
mid-step extrapolations and evaluates the palm's feedthrough with the finger's current output,
which is more accurate per step but is no exchange a standard master can express; it agrees
with libcosim only to first order in the step. With ``coupling="jacobi"`` (``simulate``,
``stepped_sine``) or :func:`simulate_jacobi` for a whole rig (finger + palm/arm + shaker +
excitation), this package computes what libcosim computes, to round-off.

The algorithm (elements: the finger FMU, LTI blocks stepped by exact ZOH, one source):

- initialisation: the finger is initialised; every block starts at x = 0 with its inputs 0; then,
  as many times as there are elements, every element's outputs are evaluated with its current
  inputs and every connection is transferred (a chain of feedthroughs settles, as in
  libcosim's initialisation);
- step k (t_k -> t_k + dt): every element steps with its inputs as they are; then its outputs
  are read, for a block ``C x_{k+1} + D u_k`` (the inputs are still those of the step, as an
  FMU's outputs read right after fmi2DoStep), and every connection is transferred.

The source holds step averages (``HandleSource.block``): its output at t_k is its average over
[t_k, t_k + dt], as the source FMUs of ``fmu_src.statespace_fmu`` give them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from fingervib import master_kernel
from fingervib.cosim.fmu import FingerFmu
from fingervib.cosim.sources import HandleSource, ZohBlock
from fingervib.errors import CosimError

FINGER = "finger"


@dataclass
class JacobiResult:
    """Signals at the communication points t_0..t_N of every element: ``values[element]``
    (N+1, len(names[element])), ``names[element]`` its output names (the finger's: every
    output of the FMU; a source's: its signals, the values it holds over the step that
    starts there)."""
    t: np.ndarray
    names: dict
    values: dict

    def __getitem__(self, key: tuple[str, str]) -> np.ndarray:
        element, name = key
        return self.values[element][:, self.names[element].index(name)]


def _endpoints(elements: dict, connections):
    """[(source element, output index, target element, input index)] with names checked."""
    out = []
    for se, sc, ee, ec in connections:
        if se not in elements or ee not in elements:
            raise CosimError(f"connection {se}.{sc} -> {ee}.{ec}: no element "
                             f"{se if se not in elements else ee!r} (have {sorted(elements)})")
        so, ti = elements[se][1], elements[ee][0]
        if sc not in so:
            raise CosimError(f"{se} has no output {sc!r}")
        if ec not in ti:
            raise CosimError(f"{ee} has no input {ec!r}")
        out.append((se, so.index(sc), ee, ti.index(ec)))
    targets = [(e, i) for _, _, e, i in out]
    if len(set(targets)) != len(targets):
        raise CosimError("an input is connected twice")
    return out


class JacobiRun:
    """One Jacobi master run (module docstring), initialised at construction and advanced
    block by block (:meth:`advance`); :func:`simulate_jacobi` documents the arguments. Source
    blocks are requested in time order, one value per step, as ``HandleSource`` requires."""

    def __init__(self, fmu: FingerFmu, source: HandleSource, dt: float,
                 parameters: Mapping[str, float] | None = None, blocks: Mapping | None = None,
                 connections=None, source_element: str = "drive"):
        from fmu_src.ssp import rig_connections
        if not dt > 0:
            raise ValueError("communication step must be > 0")
        self.fmu, self.source, self.dt, self.src = fmu, source, float(dt), source_element
        self.blocks = {name: ZohBlock(sys) for name, sys in (blocks or {}).items()}
        if FINGER in self.blocks or source_element in self.blocks or source_element == FINGER:
            raise CosimError(f"element names must differ: {FINGER!r}, {source_element!r}, blocks")
        self.elements = {FINGER: (list(fmu.inputs), list(fmu.outputs)),
                         source_element: ([], list(source.names))}
        self.elements.update({k: (b.input_names, b.output_names) for k, b in self.blocks.items()})
        self.names = {k: list(v[1]) for k, v in self.elements.items()}
        self._links = _endpoints(self.elements, rig_connections() if connections is None else connections)
        fmu.set_io(fmu.inputs, fmu.outputs)
        source.reset()
        fmu.initialize(parameters)
        self.u = {k: np.zeros(len(v[0])) for k, v in self.elements.items()}
        for b in self.blocks.values():
            b.reset()
        self.y = {FINGER: fmu.get_outputs().copy(), source_element: source.block(0.0, self.dt, 1)[0]}
        for _ in range(len(self.elements)):      # initialisation: settle the feedthrough chains
            for k, b in self.blocks.items():
                self.y[k] = b.outputs(self.u[k])
            self._transfer()
        self.k = 0

    def _transfer(self):
        for se, so, ee, ti in self._links:
            self.u[ee][ti] = self.y[se][so]

    def values(self) -> dict:
        """{element: its outputs now} (copies)."""
        return {k: np.array(v, dtype=float) for k, v in self.y.items()}

    def advance(self, n: int) -> tuple[np.ndarray, dict]:
        """Run n steps: (t (n,) at the steps' ends, {element: (n, outputs)} there)."""
        dt, fmu, y, u = self.dt, self.fmu, self.y, self.u
        held = self.source.block((self.k + 1) * dt, dt, n)   # the source at t_k+1 .. t_k+n
        rec = {k: np.empty((n, len(v))) for k, v in self.names.items()}
        with master_kernel.single_blas_thread():
            for i in range(n):
                fmu.set_inputs(u[FINGER])
                fmu.do_step((self.k + i) * dt, dt)
                for k, b in self.blocks.items():
                    b.step(u[k], dt)
                    y[k] = b.outputs(u[k])
                y[FINGER] = fmu.get_outputs().copy()
                y[self.src] = held[i]
                self._transfer()
                for k in rec:
                    rec[k][i] = y[k]
        self.k += n
        return dt * (self.k - n + 1 + np.arange(n)), rec


def simulate_jacobi(fmu: FingerFmu, source: HandleSource, duration_s: float, dt: float,
                    parameters: Mapping[str, float] | None = None, blocks: Mapping | None = None,
                    connections=None, source_element: str = "drive") -> JacobiResult:
    """Run the finger FMU (element ``"finger"``), the LTI ``blocks`` (element name -> a
    python-control ``StateSpace`` with named signals or an ``(A, B, C, D, inputs, outputs)``
    tuple) and ``source`` (element ``source_element``) for ``duration_s`` at the fixed step
    ``dt``, exchanging ``connections`` ((start element, output, end element, input), as
    ``fmu_src.ssp.rig_connections``, the default) once per step (module docstring). Inputs no
    connection feeds stay 0. ``parameters`` go to the FMU (e.g. ``{"grip_force_N_static": 30}``)."""
    n = int(round(duration_s / dt))
    if n < 1:
        raise ValueError("duration shorter than one step")
    run = JacobiRun(fmu, source, dt, parameters, blocks, connections, source_element)
    first = run.values()
    t, rec = run.advance(n)
    return JacobiResult(np.concatenate([[0.0], t]), run.names,
                        {k: np.vstack([first[k][None, :], rec[k]]) for k in rec})
