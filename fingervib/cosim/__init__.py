"""Co-simulation of FingerFE.fmu with fmpy as the master (FMI 2.0 co-simulation).

Pieces:

- :class:`FingerFmu` - one FMU instance through fmpy's ``FMU2Slave``; ``initialize()`` resets and
  re-initialises it, so one instance serves many runs (fmi2Reset: ~8 ms per run instead of ~22 ms
  for a new instance). Log messages of the FMU are collected in ``messages``.
- Handle signal sources (pluggable): :class:`SineHandle`, :class:`ChirpHandle`,
  :class:`ArrayHandle`, :class:`CallableHandle` and :class:`StateSpaceHandle` (a ZOH-stepped
  python-control block such as ``lumped.shaker.triaxial_shaker_block`` with a drive callable).
- :class:`ZohBlock` - a python-control ``StateSpace`` stepped by its exact ZOH discretisation,
  used for the optional palm/arm block that exchanges MCP motion and force with the FMU.
- :func:`simulate` - the master loop at a fixed communication step (default 1/20000 s);
  ``coupling="jacobi"`` exchanges every signal once per step at its start, as libcosim does.
- :func:`simulate_jacobi` - that Jacobi master for a whole rig of LTI blocks around the FMU
  (finger + palm/arm + shaker + excitation, the connections of ``fmu_src.ssp``): what libcosim
  computes running ``FingerRig.ssp``; :class:`SineSignals` - a sine source for any signals
  (the shaker's coil voltages).
- :func:`stepped_sine` - lock-in amplitude/phase over whole periods after the transient
  (settling checked, not assumed); :func:`swept_sine` - H1 estimate from a chirp.

Timing convention. The FMU holds each input over a communication step [t_k, t_k + dt]
(zero-order hold). Holding the *step average* of the handle signal (sources give it exactly or
to second order) instead of its value at t_k removes the half-step delay of left-point sampling
(4.5 degrees at 250 Hz for dt = 50 us). Signals exchanged with the palm/arm block are held at
the linearly extrapolated mid-step value 1.5 z_k - 0.5 z_{k-1} for the same reason. Outputs are
point values at the communication points; the transmissibility is referred to the true
(continuous) handle acceleration at those points.
"""
from fingervib.errors import CosimError
from fingervib.cosim.fmu import AXES, DEFAULT_DT, FingerFmu
from fingervib.cosim.master import COUPLINGS, DEFAULT_PALM_TO_FMU, CosimResult, _Run, simulate
from fingervib.cosim.jacobi import JacobiResult, simulate_jacobi
from fingervib.cosim.measure import (FmuSteppedSineResult, SweptSineResult, stepped_sine,
                                     swept_sine)
from fingervib.cosim.sources import (ArrayHandle, CallableHandle, ChirpHandle, HandleSource,
                                     SineHandle, SineSignals, StateSpaceHandle, ZohBlock)

__all__ = ["CosimError", "FingerFmu", "DEFAULT_DT", "AXES", "DEFAULT_PALM_TO_FMU", "CosimResult",
           "simulate", "FmuSteppedSineResult", "SweptSineResult", "stepped_sine", "swept_sine",
           "HandleSource", "SineHandle", "ChirpHandle", "ArrayHandle", "CallableHandle",
           "StateSpaceHandle", "ZohBlock", "_Run", "COUPLINGS", "JacobiResult", "SineSignals",
           "simulate_jacobi"]
