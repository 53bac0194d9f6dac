"""Running an SSP in libcosim (libcosimpy) on its own, for the rig tests: the outputs after each
step, and a stepped-sine lock-in of them (import only where libcosimpy is installed)."""
from __future__ import annotations

import numpy as np
from libcosimpy.CosimEnums import CosimVariableCausality
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver


def libcosim_step(dt: float) -> float:
    """The step libcosim takes for ``dt``: its clock counts whole nanoseconds, so a step that is
    not a whole number of them (a whole-period window's 49937.6 ns) is rounded, and the
    simulated time drifts from ``k dt`` (4 ns per 10 000 steps there: 0.4 % of a 150 Hz phasor)."""
    return int(round(dt * 1e9)) * 1e-9


def run_libcosim(ssp_path, dt, n, elements=("finger",)):
    """{element: (outputs after each of n steps (n, p), their names)}, libcosim on its own at
    the step :func:`libcosim_step` (``dt`` rounded to whole nanoseconds)."""
    log_output_level(CosimLogLevel.WARNING)
    ex = CosimExecution.from_ssp_file(str(ssp_path), step_size=int(round(dt * 1e9)))  # ns
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    idx, refs, names = {}, {}, {}
    for e in elements:
        idx[e] = ex.slave_index_from_instance_name(e)
        outs = [v for v in ex.slave_variables(idx[e])
                if CosimVariableCausality(v.causality) == CosimVariableCausality.OUTPUT]
        refs[e], names[e] = [v.reference for v in outs], [v.name.decode() for v in outs]
    ys = {e: np.empty((n, len(refs[e]))) for e in elements}
    for k in range(n):
        assert ex.step()
        for e in elements:
            ys[e][k] = obs.last_real_values(idx[e], refs[e])
    return {e: (ys[e], names[e]) for e in elements}


def rig_lockin(ssp_path, freq_hz, dt, n_settle, n_win):
    """Phasors at ``freq_hz`` of the finger's outputs and the shaker's, over the window of
    ``n_win`` steps (whole periods: ``lumped.signals.whole_period_window``) after ``n_settle``
    steps of FingerRig.ssp in libcosim: ({finger output: phasor}, {shaker output: phasor})."""
    from lumped.signals import whole_period_phasors
    n = n_settle + n_win
    runs = run_libcosim(ssp_path, dt, n, ("finger", "shaker"))
    t = libcosim_step(dt) * np.arange(1, n + 1)[n_settle:]
    return tuple(dict(zip(names, whole_period_phasors(t, y[n_settle:], freq_hz)))
                 for y, names in (runs["finger"], runs["shaker"]))
