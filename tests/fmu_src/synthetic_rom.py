"""Synthetic ROM stacks for testing the FMU machinery (NOT the finger: no FE data in here).

Per global axis, three point masses (distal, middle, proximal) in coordinates relative to the
handle, z_i = x_i - x_handle: each pressed on the handle by a spring-dashpot (stiffness rising
with the grip, as a preload stiffens tissue), chained by spring-dashpots, and the proximal mass
linked to the MCP attachment. The MCP position relative to the handle, r, would be the double
integral of (mcp_acc - handle_acc); a leaky double integrator (time constant TAU) keeps the
synthetic model asymptotically stable, as the ROM contract requires.

Absolute accelerations F_i / m_i are functions of the state only, so D = 0 and T(0) = 1.
"""
from __future__ import annotations

import numpy as np

from fmu_src import romdata

AXES = "xyz"
TAU = 0.2  # s, leak of the MCP relative-motion integrators
MASSES = (0.004, 0.006, 0.010)  # kg


def chain_model(grip_N: float, with_mcp: bool = True):
    """(A, B, C, input_names, output_names) of the synthetic model at static grip ``grip_N``."""
    scale = 1.0 + grip_N / 20.0
    inputs = list(romdata.HANDLE_INPUTS) + (list(romdata.MCP_INPUTS) if with_mcp else [])
    outputs = list(romdata.SEGMENT_OUTPUTS) + [romdata.GRIP_DYN_OUTPUT] + list(romdata.MCP_FORCE_OUTPUTS)
    ns_axis = 8 if with_mcp else 6
    n, m, p = 3 * ns_axis, len(inputs), len(outputs)
    A, B, C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((p, n))
    for a, ax in enumerate(AXES):
        o = a * ns_axis  # state block: z1..z3, v1..v3, (r, vr)
        kc = np.array([3000.0, 4000.0, 6000.0]) * scale * (1.0 + 0.3 * a)
        cc = np.array([1.2, 1.5, 2.0]) * np.sqrt(scale)
        kch, cch = 2500.0 * (1.0 + 0.1 * a), 1.0
        km, cm = 8000.0 * scale, 3.0
        K = np.diag(kc) + kch * np.array([[1, -1, 0], [-1, 2, -1], [0, -1, 1]], float)
        Cd = np.diag(cc) + cch * np.array([[1, -1, 0], [-1, 2, -1], [0, -1, 1]], float)
        if with_mcp:
            K[2, 2] += km
            Cd[2, 2] += cm
        Minv = np.diag(1.0 / np.array(MASSES))
        z, v = slice(o, o + 3), slice(o + 3, o + 6)
        A[z, v] = np.eye(3)
        # F = -K z - Cd v (+ MCP link forces); absolute acc = F/m; relative acc = F/m - a_handle.
        F_state = np.zeros((3, n))
        F_state[:, z] = -K
        F_state[:, v] = -Cd
        if with_mcp:
            r, vr = o + 6, o + 7
            F_state[2, r] += km
            F_state[2, vr] += cm
            A[r, r], A[r, vr] = -1.0 / TAU, 1.0
            A[vr, vr] = -1.0 / TAU
            B[vr, 3 + a], B[vr, a] = 1.0, -1.0
        A[v, :] = Minv @ F_state
        B[v, a] = -1.0
        for s in range(3):
            C[3 * s + a, :] = F_state[s] / MASSES[s]
        if ax == "y":  # grip axis: dynamic contact force = sum of contact spring-dashpot forces
            C[9, z] = kc
            C[9, v] = cc
        if with_mcp:  # force of the finger on the MCP attachment
            C[10 + a, o + 2], C[10 + a, o + 5] = km, cm
            C[10 + a, o + 6], C[10 + a, o + 7] = -km, -cm
        else:
            pass
    return A, B, C, inputs, outputs


def write_synthetic_stack(path, grips=(10.0, 30.0, 50.0), with_mcp: bool = True):
    """Write a stack of ``chain_model`` at ``grips`` to ``path``; returns the path."""
    models = [chain_model(g, with_mcp) for g in grips]
    _, _, _, inputs, outputs = models[0]
    return romdata.save_rom_stack(
        path, [M[0] for M in models], [M[1] for M in models], [M[2] for M in models], grips,
        inputs, outputs, provenance={"source": "tests/fmu_src/synthetic_rom.py (synthetic, not FE)"})


def modal_integrated_model(grip_N: float, seed: int = 0):
    """(A, B, C, D, input_names, output_names, triples) of a random stable ROM shaped like the
    vector-fitted finger ROMs (romdata format 2): ROM inputs acc, vel and disp of the handle and
    the MCP (three integrated triples per point), A in real modal form (2x2 pole pairs and 1x1
    real poles) plus one dense 3x3 block, B sparse on the acc, vel and disp columns, dense C, and
    D on the vel/disp columns only. Random numbers, not the finger: it only has the finger's
    structure, so the FMUs' handling of that structure can be tested."""
    rng = np.random.default_rng(seed)
    points = ("handle", "mcp")
    acc = [f"{p}_acc_{a}" for p in points for a in AXES]
    vel = [f"{p}_vel_{a}" for p in points for a in AXES]
    disp = [f"{p}_disp_{a}" for p in points for a in AXES]
    inputs = disp + vel + acc
    triples = [(a, v, d) for a, v, d in zip(acc, vel, disp)]
    outputs = list(romdata.SEGMENT_OUTPUTS) + [romdata.GRIP_DYN_OUTPUT] + list(romdata.MCP_FORCE_OUTPUTS)
    scale = 1.0 + grip_N / 40.0
    blocks = []
    for f in np.geomspace(20.0, 4000.0, 9):
        z = rng.uniform(0.05, 0.4)
        sig, om = -z * 2 * np.pi * f * scale, 2 * np.pi * f * np.sqrt(1 - z * z) * scale
        blocks.append(np.array([[sig, om], [-om, sig]]))
    for f in (15.0, 300.0, 2500.0):
        blocks.append(np.array([[-2 * np.pi * f * scale]]))
    M = rng.standard_normal((3, 3))
    blocks.append(-2 * np.pi * 150.0 * (np.eye(3) + 0.3 * (M - M.T)) * scale)  # stable, not modal
    A = np.zeros((sum(b.shape[0] for b in blocks),) * 2)
    o = 0
    for b in blocks:
        A[o:o + b.shape[0], o:o + b.shape[0]] = b
        o += b.shape[0]
    n, m, p = A.shape[0], len(inputs), len(outputs)
    B = np.zeros((n, m))
    for i in range(n):  # each state driven by one or two ROM inputs, as in the fitted ROMs
        for j in rng.choice(m, size=rng.integers(1, 3), replace=False):
            B[i, j] = rng.standard_normal() * (2 * np.pi * 1000.0 if inputs[j] in acc else 10.0)
    C = rng.standard_normal((p, n))
    D = np.zeros((p, m))
    D[:, [inputs.index(x) for x in vel + disp]] = rng.standard_normal((p, 12)) * np.r_[[1e2] * 6, [1e5] * 6]
    return A, B, C, D, inputs, outputs, triples


def write_modal_integrated_stack(path, grips=(10.0, 30.0, 50.0)):
    """A stack of ``modal_integrated_model`` (seed per level) at ``grips``; returns the path."""
    models = [modal_integrated_model(g, seed=i) for i, g in enumerate(grips)]
    _, _, _, _, inputs, outputs, triples = models[0]
    return romdata.save_rom_stack(
        path, [M[0] for M in models], [M[1] for M in models], [M[2] for M in models], grips,
        inputs, outputs, D=[M[3] for M in models], integrated_inputs=triples,
        provenance={"source": "tests/fmu_src/synthetic_rom.py (random modal, not FE)"})
