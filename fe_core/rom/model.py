"""The reduced model the FMU steps (``ReducedModel``) and its ``.npz`` file format."""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Mapping

import numpy as np

FORMAT = "fingervib-rom"
FORMAT_VERSION = 1


class UnstableModelError(RuntimeError):
    """A reduced model has a pole with Re ≥ 0."""


class ROMFileError(ValueError):
    """A ROM file is missing, corrupt or not a fingervib ROM."""



def _bands_tuple(names, limits, targets):
    return tuple((str(n), float(l[0]), float(l[1]), None if not np.isfinite(t) else float(t))
                 for n, l, t in zip(names, limits, targets))


@dataclass(frozen=True, eq=False)
class ReducedModel:
    """Continuous-time, strictly proper, stable ROM  x' = A x + B u, y = C x (+ D u, D = 0).

    Inputs are handle accelerations, outputs segment accelerations and forces (SI). Error
    figures are % of each curve's peak (``meta['input_groups']``: of the output's peak over
    a vector input, :func:`curve_peaks`) per band (``band_names``/``band_limits_hz``):
    ``error_estimate_pct`` from the n vs n − 6 comparison on a dense grid,
    ``holdout_error_pct`` from solves never used in the fit (NaN: no hold-out in that band),
    both maxima over curves; ``curve_error_pct`` (bands, p, m) is the larger of both per curve.
    """
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    poles: np.ndarray
    sample_freqs_hz: np.ndarray
    holdout_freqs_hz: np.ndarray = field(default_factory=lambda: np.zeros(0))
    band_names: tuple[str, ...] = ()
    band_limits_hz: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    band_targets_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_estimate_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    holdout_error_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    curve_error_pct: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))
    converged: bool = False
    n_solves: int = 0
    name: str = "finger_rom"
    grip_force_N: float | None = None
    meta: Mapping = field(default_factory=dict)

    def __post_init__(self):
        n = self.A.shape[0]
        m, p = len(self.input_names), len(self.output_names)
        shapes = {"A": (n, n), "B": (n, m), "C": (p, n), "D": (p, m)}
        for key, shp in shapes.items():
            arr = getattr(self, key)
            if arr.shape != shp:
                raise ValueError(f"{key} has shape {arr.shape}, expected {shp}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key} has non-finite entries")
        eig = np.linalg.eigvals(self.A) if n else np.zeros(0)
        if n and np.max(eig.real) >= 0:
            raise UnstableModelError(
                f"ROM {self.name!r} is not asymptotically stable: max Re(eig A) = {np.max(eig.real):.3g}")

    # -- derived --------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def order(self) -> int:
        """Number of fitted common poles (each conjugate pair counts two)."""
        return self.poles.size

    @property
    def bands(self):
        return _bands_tuple(self.band_names, self.band_limits_hz, self.band_targets_pct)

    @property
    def error_pct(self) -> dict[str, float]:
        """Stated error per band: max of estimate and hold-out check (% of peak)."""
        both = np.fmax(self.error_estimate_pct, self.holdout_error_pct)
        return {n: float(e) for n, e in zip(self.band_names, both)}

    @cached_property
    def _modal(self):
        # A is block diagonal with normal 2×2 blocks (see realise), so V is well conditioned
        lam, V = np.linalg.eig(self.A)
        return lam, self.C @ V, np.linalg.solve(V, self.B)

    def frequency_response(self, f_hz) -> np.ndarray:
        """H(i 2π f) (K, p, m) from the eigen (diagonal) form C V diag(1/(s − λ)) V⁻¹ B:
        O(K n p m), no linear solve per frequency."""
        lam, CV, VB = self._modal
        s = 2j * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float))
        H = np.einsum("pn,kn,nm->kpm", CV, 1.0 / (s[:, None] - lam[None, :]), VB)
        return H + self.D[None].astype(complex)

    def dc_gain(self) -> np.ndarray:
        """H(0) = −C A⁻¹ B + D."""
        return -self.C @ np.linalg.solve(self.A, self.B) + self.D

    def to_statespace(self):
        """python-control ``StateSpace`` with named signals (connect by name in interconnect)."""
        import control as ct
        return ct.ss(self.A, self.B, self.C, self.D, inputs=list(self.input_names),
                     outputs=list(self.output_names), name=self.name)

    # -- persistence ------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write ``.npz`` (no pickles) atomically (``fe_core.atomic``: a temporary file in the
        same folder, then ``os.replace``, so readers never see a half-written ROM), with the
        umask's mode like every file the project writes."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta_json = json.dumps(dict(self.meta), sort_keys=True)  # fails early if not JSON-able
        arrays = dict(
            format=np.array(FORMAT), format_version=np.array(FORMAT_VERSION),
            A=self.A, B=self.B, C=self.C, D=self.D,
            input_names=np.array(self.input_names, dtype=str),
            output_names=np.array(self.output_names, dtype=str),
            poles=np.asarray(self.poles, dtype=complex),
            sample_freqs_hz=np.asarray(self.sample_freqs_hz, float),
            holdout_freqs_hz=np.asarray(self.holdout_freqs_hz, float),
            band_names=np.array(self.band_names, dtype=str),
            band_limits_hz=np.asarray(self.band_limits_hz, float).reshape(-1, 2),
            band_targets_pct=np.asarray(self.band_targets_pct, float),
            error_estimate_pct=np.asarray(self.error_estimate_pct, float),
            holdout_error_pct=np.asarray(self.holdout_error_pct, float),
            curve_error_pct=np.asarray(self.curve_error_pct, float),
            converged=np.array(bool(self.converged)), n_solves=np.array(int(self.n_solves)),
            name=np.array(self.name),
            grip_force_N=np.array(np.nan if self.grip_force_N is None else float(self.grip_force_N)),
            metadata_json=np.array(meta_json),
        )
        from fe_core.atomic import atomic_write  # the project's one temp/mode/fsync/replace
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
        return path

    @classmethod
    def load(cls, path) -> "ReducedModel":
        """Read a file written by :meth:`save`; any defect raises :class:`ROMFileError` naming
        the file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise ROMFileError(f"cannot read ROM file {path}: {exc}") from exc
        if str(d.get("format", "")) != FORMAT:
            raise ROMFileError(f"{path} is not a {FORMAT!r} file (format key: {d.get('format')!r})")
        if int(d["format_version"]) != FORMAT_VERSION:
            raise ROMFileError(f"{path}: format_version {int(d['format_version'])} unsupported")
        try:
            grip = float(d["grip_force_N"])
            return cls(
                A=d["A"], B=d["B"], C=d["C"], D=d["D"],
                input_names=tuple(str(x) for x in d["input_names"]),
                output_names=tuple(str(x) for x in d["output_names"]),
                poles=d["poles"], sample_freqs_hz=d["sample_freqs_hz"],
                holdout_freqs_hz=d["holdout_freqs_hz"],
                band_names=tuple(str(x) for x in d["band_names"]),
                band_limits_hz=d["band_limits_hz"], band_targets_pct=d["band_targets_pct"],
                error_estimate_pct=d["error_estimate_pct"], holdout_error_pct=d["holdout_error_pct"],
                curve_error_pct=d["curve_error_pct"], converged=bool(d["converged"]),
                n_solves=int(d["n_solves"]), name=str(d["name"]),
                grip_force_N=None if np.isnan(grip) else grip,
                meta=json.loads(str(d["metadata_json"])),
            )
        except (KeyError, ValueError, TypeError) as exc:  # incl. JSON errors and bad shapes
            raise ROMFileError(f"{path}: invalid ROM content: {exc!r}") from exc
