"""Matching estimated cells to the truth and the usual detection and error metrics.

Besides precision, recall, F1, the Jaccard index and per-axis RMSE, the
localization-microscopy challenge's *efficiency* (Sage et al. 2019, Nat. Methods
16, 387) is reported as DECODE (Speiser et al. 2021) computes it: lateral with
the lateral RMSE ``sqrt(mean(dx**2 + dy**2))`` and alpha = 1 / nm, axial with
the z RMSE and alpha = 0.5 / nm, and their mean (:func:`efficiency`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import InputError

__all__ = [
    "Evaluation",
    "evaluate",
    "match",
    "match_frames",
    "FrameMatch",
    "efficiency",
    "LATERAL_ALPHA_PER_NM",
    "AXIAL_ALPHA_PER_NM",
]

#: Weight of the lateral RMSE in the lateral efficiency (1 / nm; Sage et al. 2019, DECODE).
LATERAL_ALPHA_PER_NM = 1.0
#: Weight of the axial RMSE in the axial efficiency (1 / nm; Sage et al. 2019, DECODE).
AXIAL_ALPHA_PER_NM = 0.5


def _points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} has shape {a.shape}; expected (n, 3) positions x, y, z (um)")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has NaN or infinite positions")
    return a


def efficiency(jaccard: float, rmse_nm: float, alpha_per_nm: float) -> float:
    """The localization-microscopy challenge's efficiency, in percent.

    ``E = 100 - sqrt((100 (1 - JI))**2 + alpha**2 RMSE**2)``: 100 for a perfect
    detection with no error, lower with every miss, false positive and nm of
    error; it can be negative. DECODE's ``decode.evaluation.metric.efficiency``
    returns the same number divided by 100.

    Parameters
    ----------
    jaccard : float
        Jaccard index TP / (TP + FP + FN), between 0 and 1.
    rmse_nm : float
        RMSE of the matched pairs (nm); NaN when nothing matched (then E is NaN).
    alpha_per_nm : float
        Weight of the RMSE (1 / nm): 1 lateral, 0.5 axial in the challenge.

    Returns
    -------
    float
        The efficiency (percent).

    Examples
    --------
    The challenge's worked example (Sage et al. 2019, Methods):

    >>> round(efficiency(0.91204, 32.077, 1.0), 1)
    66.7
    """
    return float(100.0 - np.hypot(100.0 * (1.0 - jaccard), alpha_per_nm * rmse_nm))


def match(
    estimate: np.ndarray, truth: np.ndarray, max_dist_um: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-total-distance one-to-one matching with a distance gate.

    Parameters
    ----------
    estimate : ndarray, shape (n_est, 3)
    truth : ndarray, shape (n_true, 3)
        Positions (x, y, z) in um.
    max_dist_um : float
        Pairs farther apart than this (3D Euclidean) are never matched.

    Returns
    -------
    est_index, true_index : ndarray of int
        The matched pairs.

    Examples
    --------
    >>> import numpy as np
    >>> match(np.array([[0.0, 0, 0], [20, 0, 0]]), np.array([[19.0, 0, 0], [1, 0, 0]]))
    (array([0, 1]), array([1, 0]))
    """
    e = _points(estimate, "estimate")
    t = _points(truth, "truth")
    if not (np.isfinite(max_dist_um) and max_dist_um > 0):
        raise InputError(f"max_dist_um = {max_dist_um} must be > 0")
    if len(e) == 0 or len(t) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd coordinates: inf, gated out
        d = np.linalg.norm(e[:, None, :] - t[None, :, :], axis=2)
    # gated pairs cost more than all allowed ones together: the assignment takes as many
    # allowed pairs as it can, then the closest (finite even when d overflows)
    big = (min(len(e), len(t)) + 1.0) * max_dist_um + 1.0
    cost = np.where(d <= max_dist_um, d, big)
    r, c = linear_sum_assignment(cost)
    keep = d[r, c] <= max_dist_um
    return r[keep], c[keep]


@dataclass(frozen=True)
class Evaluation:
    """Detection counts, rates and position errors (um) over matched pairs.

    ``rmse_lateral_um`` is ``sqrt(mean(dx**2 + dy**2))`` (DECODE's lateral RMSE);
    ``efficiency_lateral`` and ``efficiency_axial`` are :func:`efficiency` (percent)
    of the Jaccard index with the lateral RMSE (alpha 1 / nm) and with the z RMSE
    (alpha 0.5 / nm), both in nm; ``efficiency_mean`` is their mean (DECODE's
    ``effcy_vol``). All NaN when nothing matched. With frames (:func:`match_frames`)
    the counts are summed over the frames, and a table without frames counts once
    per frame of the other.
    """

    n_estimated: int
    n_true: int
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float
    jaccard: float
    rmse_x_um: float
    rmse_y_um: float
    rmse_z_um: float
    rmse_3d_um: float
    bias_x_um: float
    bias_y_um: float
    bias_z_um: float
    max_dist_um: float
    rmse_lateral_um: float = float("nan")
    efficiency_lateral: float = float("nan")
    efficiency_axial: float = float("nan")
    efficiency_mean: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)

    def _efficiency_text(self) -> str:
        """The efficiencies where they mean something (finite, none below 0), else why not."""
        values = (self.efficiency_lateral, self.efficiency_axial, self.efficiency_mean)
        if not all(np.isfinite(values)):
            return "none (nothing matched)"
        if min(values) < 0:
            return (
                f"not shown: made for nm errors, it falls below 0 at RMSEs of "
                f"{self.rmse_lateral_um:.2g} um lateral, {self.rmse_z_um:.2g} um axial "
                "(--json has the numbers)"
            )
        return ", ".join(f"{v:.1f}" for v in values)

    def table(self) -> str:
        """A plain-text table, one metric per line."""
        rows = [
            ("estimated / true", f"{self.n_estimated} / {self.n_true}"),
            ("TP / FP / FN", f"{self.tp} / {self.fp} / {self.fn}"),
            ("precision", f"{self.precision:.3f}"),
            ("recall", f"{self.recall:.3f}"),
            ("F1", f"{self.f1:.3f}"),
            ("Jaccard", f"{self.jaccard:.3f}"),
            (
                "RMSE x, y, z (um)",
                f"{self.rmse_x_um:.2f}, {self.rmse_y_um:.2f}, {self.rmse_z_um:.2f}",
            ),
            ("RMSE 3D (um)", f"{self.rmse_3d_um:.2f}"),
            ("RMSE lateral (um)", f"{self.rmse_lateral_um:.2f}"),
            ("efficiency lat, ax, mean (%)", self._efficiency_text()),
            (
                "bias x, y, z (um)",
                f"{self.bias_x_um:+.2f}, {self.bias_y_um:+.2f}, {self.bias_z_um:+.2f}",
            ),
            ("match gate (um)", f"{self.max_dist_um:g}"),
        ]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def _frames(frames: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    if frames is None:
        return None
    f = np.asarray(frames)
    if f.shape != (n,):
        raise InputError(f"{name} has {f.size} entries for {n} positions; give one frame each")
    if not (np.all(np.isfinite(f)) and np.all(f == np.round(f))):
        raise InputError(f"{name} holds values that are not whole frame numbers")
    return f.astype(np.int64)


def match_frames(
    estimate: np.ndarray,
    truth: np.ndarray,
    max_dist_um: float = 10.0,
    *,
    estimate_frames: np.ndarray | None = None,
    truth_frames: np.ndarray | None = None,
) -> FrameMatch:
    """:func:`match` within each frame.

    Parameters
    ----------
    estimate : ndarray, shape (n_est, 3)
    truth : ndarray, shape (n_true, 3)
        Positions (x, y, z) in um.
    max_dist_um : float
        The matching gate (um, 3D).
    estimate_frames, truth_frames : ndarray of int, shape (n_est,) / (n_true,), optional
        The frame of each position. Positions without frames (None) are one scene seen
        in every frame of the other table (a static truth, as ``lfmloc simulate``'s
        ``truth.csv`` of a recording); when neither has frames, all is one frame.

    Returns
    -------
    FrameMatch
        Matched pairs as indices into ``estimate`` and ``truth``, and the counts of
        estimates and true positions the metrics take (a frameless table counts once
        per frame of the other).

    Raises
    ------
    InputError
        When both tables have frames and no frame is in both.
    """
    e = _points(estimate, "estimate")
    t = _points(truth, "truth")
    fe = _frames(estimate_frames, len(e), "estimate_frames")
    ft = _frames(truth_frames, len(t), "truth_frames")
    if fe is None and ft is None:
        ie, it = match(e, t, max_dist_um)
        return FrameMatch(ie, it, len(e), len(t), 1)
    if fe is not None and ft is not None:
        common = np.intersect1d(fe, ft)
        if len(fe) and len(ft) and common.size == 0:
            raise InputError(
                f"the estimate's frames ({_span(fe)}) and the truth's ({_span(ft)}) do not "
                "overlap; compare tables of the same frames"
            )
        frames = np.union1d(fe, ft)
        n_est, n_true = len(e), len(t)
    else:
        frames = np.unique(fe if fe is not None else ft)
        n_est = len(e) if fe is not None else len(e) * len(frames)
        n_true = len(t) if ft is not None else len(t) * len(frames)
    pairs_e, pairs_t = [], []
    all_e, all_t = np.arange(len(e)), np.arange(len(t))
    for f in frames:
        se = all_e if fe is None else np.flatnonzero(fe == f)
        st = all_t if ft is None else np.flatnonzero(ft == f)
        ie, it = match(e[se], t[st], max_dist_um)
        pairs_e.append(se[ie])
        pairs_t.append(st[it])
    ie = np.concatenate(pairs_e) if pairs_e else np.zeros(0, int)
    it = np.concatenate(pairs_t) if pairs_t else np.zeros(0, int)
    return FrameMatch(ie, it, n_est, n_true, len(frames))


def _span(f: np.ndarray) -> str:
    u = np.unique(f)
    return f"frame {u[0]}" if u.size == 1 else f"{u.size} frames, {u[0]}..{u[-1]}"


class FrameMatch(NamedTuple):
    """The pairs :func:`match_frames` found and what the metrics count."""

    est_index: np.ndarray
    true_index: np.ndarray
    n_estimated: int
    n_true: int
    n_frames: int


def evaluate(
    estimate: np.ndarray,
    truth: np.ndarray,
    max_dist_um: float = 10.0,
    *,
    estimate_frames: np.ndarray | None = None,
    truth_frames: np.ndarray | None = None,
) -> Evaluation:
    """Match ``estimate`` to ``truth`` (:func:`match_frames`: within each frame when
    frames are given) and compute the metrics over every frame together.

    RMSE and bias (estimate minus truth) are over matched pairs; NaN when
    nothing matched. Precision is 1 and recall 1 by convention when there is
    nothing to find and nothing was found. The efficiencies (:func:`efficiency`)
    take the RMSE in nm; on the scale of cells (errors of a micrometre or more)
    they are far below 0, and are there to compare with localization-microscopy
    tools on the challenge's scale (:meth:`Evaluation.table` then says so instead
    of printing them).

    Examples
    --------
    >>> import numpy as np
    >>> ev = evaluate(np.array([[1.0, 0, 0], [50, 0, 0]]), np.array([[0.0, 0, 0]]))
    >>> ev.tp, ev.fp, ev.fn, ev.precision, ev.rmse_x_um
    (1, 1, 0, 0.5, 1.0)
    """
    e = _points(estimate, "estimate")
    t = _points(truth, "truth")
    m = match_frames(e, t, max_dist_um, estimate_frames=estimate_frames, truth_frames=truth_frames)
    ie, it, n_e, n_t = m.est_index, m.true_index, m.n_estimated, m.n_true
    tp = len(ie)
    fp = n_e - tp
    fn = n_t - tp
    precision = tp / n_e if n_e else (1.0 if n_t == 0 else 0.0)
    recall = tp / n_t if n_t else 1.0
    f1 = 2 * tp / (2 * tp + fp + fn) if (tp + fp + fn) else 1.0
    jac = tp / (tp + fp + fn) if (tp + fp + fn) else 1.0
    if tp:
        diff = e[ie] - t[it]
        rmse = np.sqrt(np.mean(diff**2, axis=0))
        r3 = float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))
        lateral = float(np.sqrt(np.mean(diff[:, 0] ** 2 + diff[:, 1] ** 2)))
        bias = diff.mean(axis=0)
    else:
        rmse = bias = np.full(3, np.nan)
        r3 = lateral = float("nan")
    eff_lat = efficiency(jac, 1000.0 * lateral, LATERAL_ALPHA_PER_NM)
    eff_ax = efficiency(jac, 1000.0 * float(rmse[2]), AXIAL_ALPHA_PER_NM)
    return Evaluation(
        n_e,
        n_t,
        tp,
        fp,
        fn,
        precision,
        recall,
        f1,
        jac,
        float(rmse[0]),
        float(rmse[1]),
        float(rmse[2]),
        r3,
        float(bias[0]),
        float(bias[1]),
        float(bias[2]),
        float(max_dist_um),
        lateral,
        eff_lat,
        eff_ax,
        (eff_lat + eff_ax) / 2,
    )
