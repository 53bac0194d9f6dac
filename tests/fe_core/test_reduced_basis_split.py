"""fe_core.reduced_basis_split on the coarse finger split at the MCP: the reduced responses of
all 13 outputs × 6 inputs against direct split solves at frequencies that are no expansion
points, in the ROM's measure (per output and vector input, forces per acceleration)."""
import numpy as np
import pytest

from fe_core.reduced_basis import affine_terms
from fe_core.reduced_basis_split import SplitReducedBasis
from fe_core.split import split_finger_model
from fingervib.config import load_config
from fingervib.stages import mesh as st_mesh


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    cfg = load_config()
    mesh = st_mesh.mesh_stage(cfg, "coarse", tmp_path_factory.getbasetemp() / "rbsplit-cache")
    return split_finger_model(st_mesh.linear_model_stage(cfg, mesh, "coarse"), cfg.palm_arm.mass_kg)


def test_affine_load_includes_the_viscoelastic_coupling(split):
    """Σ φ_k(ω) B_k of affine_terms equals the prescribed-motion rhs (with its B_visco)."""
    m = split.model
    assert m.B_visco, "the split finger's MCP columns couple through the Prony stiffness"
    _, loads = affine_terms(m)
    for f in (3.0, 250.0, 4100.0):
        w = 2 * np.pi * f
        b = sum(complex(np.asarray(phi(np.array([w])))[0]) * B for B, phi in loads)
        np.testing.assert_allclose(b, m.rhs(w), rtol=0, atol=1e-12 * np.abs(m.rhs(w)).max())


@pytest.mark.slow
def test_reduced_split_equals_direct_within_its_tolerance(split):
    tol = 1e-3
    rb = SplitReducedBasis.of(split, 0.05, 5000.0, tol=tol, n_initial=8,
                              points_per_step=3).reduce()
    assert rb.converged
    # off the expansion points and off the trial grid
    f = np.array([0.7, 23.3, 151.0, 612.0, 1777.0, 3900.0])
    assert np.min(np.abs(np.log(f[:, None] / np.asarray(rb.expansion_Hz)[None]))) > 0.01
    direct = split.responses(f)
    Y = rb.solve(f)
    assert Y.shape == direct.shape == (f.size, 13, 6)
    scale = rb.output_scale(f)[:, :, None] / rb.trial_peaks()
    true = np.abs(direct - Y) * scale
    # the certificate holds on the trial grid; between its points allow a factor 2
    assert true.max() <= 2 * tol, true.max(axis=(1, 2))
    assert true[:, 9:].max() <= 2 * tol    # the force rows (grip, MCP) too
    # the estimate tracks the true error where it is above round-off (the sweep's factor 3)
    est = np.abs(rb.output_error_estimate(f)) * scale
    sig = true > 1e-2 * true.max()
    ratio = est[sig] / true[sig]
    assert sig.sum() >= 6 and ratio.min() > 1 / 3 and ratio.max() < 3, (ratio.min(), ratio.max())


@pytest.mark.slow
def test_banded_bases_equal_direct_within_their_tolerance(split):
    """The ROM sampling's per-band bases (``fingervib.system_model.ROM_RB_BANDS``): direct
    split solves at frequencies in every band, off the expansion points and the trial grids,
    agree within the tolerance (factor 2 between trial points) in the ROM's measure against
    the peaks over all bands; a shared band edge is factorised once, the initial points in
    two worker processes."""
    from fe_core.reduced_basis_split import BandedSplitReducedBasis
    from fingervib.system_model import ROM_RB_BANDS
    tol = 1e-3
    b = dict(ROM_RB_BANDS)
    edges = b.pop("edges_hz")
    # the initial points' moments from two worker processes (as the ROM stage does)
    rb = BandedSplitReducedBasis(split, edges, tol, initial_Hz=b.pop("initial_hz"),
                                 **b).reduce(workers=2)
    assert rb.prefetch_factorisations == len({f for fs in rb.initial_Hz for f in fs})
    assert rb.converged and rb.max_trial_estimate <= tol
    assert rb.n_factorisations == len(set(rb.expansion_Hz))   # the edges once
    assert len(rb.expansion_Hz) > len(set(rb.expansion_Hz))     # ... though both bands use them
    f = np.array([0.33, 7.7, 23.3, 151.0, 612.0, 1777.0, 3900.0])
    assert np.min(np.abs(np.log(f[:, None] / np.asarray(rb.expansion_Hz)[None]))) > 0.01
    assert set(rb.band_of(f)) == set(range(len(edges) - 1))
    direct = split.responses(f)
    Y = rb.solve(f)
    scale = rb.output_scale(f)[:, :, None] / rb.trial_peaks()
    true = np.abs(direct - Y) * scale
    assert true.max() <= 2 * tol, true.max(axis=(1, 2))
    assert true[:, 9:].max() <= 2 * tol    # the force rows
