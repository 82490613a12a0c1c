"""Keeping a filter's covariance symmetric positive definite (issue 14, item 5).

An unscented filter needs a Cholesky factor of ``P`` for its sigma points. Rounding, a negative
zeroth covariance weight (Merwe's scaled points with a small α give ``W_c0 ≈ −96`` for 12
states) and rotation residuals that wrap near π can leave ``P`` indefinite, and filterpy then
raises ``LinAlgError`` from ``scipy.linalg.cholesky``. :func:`repair_covariance` is the single
place that checks and repairs a covariance; :class:`CovarianceGuard` wraps it with the counters
and the one log line per event that a filter reports.

Repair (Higham 1988, "Computing a nearest symmetric positive semidefinite matrix", Linear
Algebra Appl. 103): symmetrise, then clip the eigenvalues from below at a floor relative to the
largest one (and an absolute floor), which is the nearest (Frobenius) positive definite matrix
with that spectrum bound. A covariance with NaN or infinite entries cannot be repaired: it is
replaced by the filter's initial covariance (a reset).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cans.config.validation import check_array

__all__ = ["CovarianceGuard", "is_positive_definite", "repair_covariance"]

_log = logging.getLogger("cans.slam.covariance")

#: Smallest eigenvalue kept after a repair, relative to the largest.
RELATIVE_FLOOR = 1e-12
#: Smallest eigenvalue kept after a repair, absolute (variance units of the state).
ABSOLUTE_FLOOR = 1e-15


def is_positive_definite(P: np.ndarray) -> bool:
    """Whether the (n, n) matrix ``P`` is finite, symmetric to rounding and has a Cholesky
    factor (the test the sigma points need)."""
    if not np.all(np.isfinite(P)):
        return False
    scale = max(float(np.max(np.abs(P))), 1e-300)
    if np.max(np.abs(P - P.T)) > 1e-9 * scale:
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def repair_covariance(
    P: np.ndarray,
    *,
    relative_floor: float = RELATIVE_FLOOR,
    absolute_floor: float = ABSOLUTE_FLOOR,
) -> tuple[np.ndarray, str]:
    """Return a symmetric positive definite version of the covariance ``P`` and what was done.

    Parameters
    ----------
    P : numpy.ndarray
        (n, n) covariance, any units (those of the state).
    relative_floor, absolute_floor : float
        Eigenvalues below ``max(relative_floor · λ_max, absolute_floor)`` are raised to it.

    Returns
    -------
    P_out : numpy.ndarray
        (n, n) float64: ``P`` symmetrised (``(P + Pᵀ) / 2``) when that is already positive
        definite, else with its eigenvalues clipped; a copy of the input values where it is
        NaN or infinite (the caller must reset).
    action : str
        ``"ok"`` (only symmetrised, a difference of rounding), ``"repaired"`` (eigenvalues
        clipped) or ``"nonfinite"`` (not repairable).
    """
    M = check_array(P, "P", ndim=2)
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"P: expected a square matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        return M.copy(), "nonfinite"
    S = 0.5 * (M + M.T)
    try:
        np.linalg.cholesky(S)
        return S, "ok"
    except np.linalg.LinAlgError:
        pass
    w, V = np.linalg.eigh(S)
    floor = max(relative_floor * max(float(w.max()), 0.0), absolute_floor)
    w = np.maximum(w, floor)
    out = (V * w) @ V.T
    out = 0.5 * (out + out.T)
    # the clipped reconstruction can still miss Cholesky by rounding when the spread of the
    # spectrum is near 1 / eps: add the floor to the diagonal until it passes
    for _ in range(8):
        try:
            np.linalg.cholesky(out)
            break
        except np.linalg.LinAlgError:
            out = out + np.eye(len(out)) * floor
            floor *= 10.0
    return out, "repaired"


@dataclass
class CovarianceGuard:
    """Checks a filter's covariance, repairs or resets it, counts and logs each event.

    Parameters
    ----------
    P0 : numpy.ndarray
        (n, n) the covariance a reset returns to (the filter's initial one).
    name : str
        The filter's name in the log line.

    Attributes
    ----------
    repairs, resets : int
        Events so far (a repair clipped eigenvalues; a reset replaced a non-finite ``P``).
    smallest_eigenvalue : float
        The smallest eigenvalue seen before the last repair (for the log and tests).
    """

    P0: np.ndarray
    name: str = "ukf"
    repairs: int = 0
    resets: int = 0
    smallest_eigenvalue: float = field(default=0.0)

    def check(self, P: np.ndarray, where: str) -> tuple[np.ndarray, str]:
        """The covariance to continue with and the action (:func:`repair_covariance`'s, or
        ``"reset"``); one warning per repair or reset, naming ``where`` it happened."""
        out, action = repair_covariance(P)
        if action == "repaired":
            self.repairs += 1
            w = np.linalg.eigvalsh(0.5 * (P + P.T))
            self.smallest_eigenvalue = float(w.min())
            _log.warning(
                "%s: covariance not positive definite at %s (smallest eigenvalue %.3g of "
                "largest %.3g): eigenvalues clipped (repair %d)",
                self.name,
                where,
                w.min(),
                w.max(),
                self.repairs,
            )
        elif action == "nonfinite":
            self.resets += 1
            out = np.array(self.P0, dtype=np.float64, copy=True)
            action = "reset"
            _log.warning(
                "%s: covariance not finite at %s: reset to the initial covariance (reset %d)",
                self.name,
                where,
                self.resets,
            )
        return out, action
