"""Every choice of the localization pipeline, with its default and the reason for it."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import InputError
from . import dictionary

__all__ = ["Settings", "paper_settings", "PURIFY", "EPIS", "MODEL_FIELDS", "DETECT_SIGMA_FIT",
           "DETECT_SIGMA_NO_FIT"]

#: Purification choices (see :mod:`lfmloc.decode.purify`).
PURIFY = ("svd", "rpca", "highpass", "svd+highpass", "none")
#: Which EPIs are coded.
EPIS = ("both", "horizontal")
#: The settings that the prepared models (dictionary, fit stacks) depend on; changing
#: any of them needs :func:`lfmloc.localize.prepare` again.
MODEL_FIELDS = (
    "kind", "radius_um", "depth_min_um", "depth_max_um", "depth_step_um", "small_radius_um",
    "radius_range_rel", "radius_step_rel",
)  # fmt: skip
#: The largest number of depth planes a dictionary may have (a sanity bound, 20x the default).
MAX_DEPTHS = 2500
#: Default ``detect_sigma`` with the fit (the fit's tests decide what is a cell) ...
DETECT_SIGMA_FIT = 4.0
#: ... and without it (``refine`` False: the detection is the result).
DETECT_SIGMA_NO_FIT = 10.0


@dataclass(frozen=True)
class Settings:
    """Options of :func:`lfmloc.localize.localize`.

    The defaults are lfmloc's pipeline; :func:`paper_settings` gives Song et
    al. 2020's. Lengths are in micrometres at the specimen, brightness in
    detected photons. Where a default was tuned, the frames it was tuned on
    are named: "the 1024 px frames" are the 1024 x 1024 simulated frames of
    the paper's optics (10 um cells at -40..40 um, 2e4-1e5 photons, with and
    without scattering; docs/results.md), "the 2048 px frames" those of
    ``benchmarks/bench_localize.py``.

    Attributes
    ----------
    kind : {"ball", "point", "ray"}
        Atoms of the depth dictionary (:mod:`lfmloc.localize.dictionary`).
        Default ``"ball"``: the paper's; the sparsest codes of the three on
        the 1024 px frames (62 non-zeros per cell against 71 for rays and 86
        for points).
    radius_um : float
        ``r*``, the radius of the ball in the atoms and in the fit's model
        (um). Default 5, a 10 um cell body (the paper's). ``0`` fits point
        sources (beads), with point atoms.
    depth_min_um, depth_max_um, depth_step_um : float
        The depth grid of the atoms and of the fit's source lattice (um,
        ``z > 0`` deeper). Default -60 to 60 um in 1 um steps, the paper's
        range. Cells are found only inside it; the fit is continuous in
        depth, so the step sets the coding's depth resolution, not the
        precision.
    purify : {"highpass", "svd", "rpca", "svd+highpass", "none"}
        Background removal before the coding (:mod:`lfmloc.decode.purify`).
        Default ``"highpass"``: each view minus its Gaussian smoothing; the
        paper's rank-1 SVD removes cells within a few um of focus along with
        the background (docs/localization.md, section 2).
    purify_rank : int
        Rank of the SVD background (``"svd"``). Default 1 (the paper's).
    highpass_sigma_um : float
        Width of the smoothing of ``"highpass"`` (um). Default 10: twice a
        cell's radius, so a cell survives and a background varying over
        25 um or more is removed.
    epis : {"both", "horizontal"}
        Code horizontal and vertical EPIs (default: the score is the
        geometric mean of both, so a candidate must respond in both
        directions, and the row position is measured, not the strongest
        row's) or horizontal only (the paper).
    lam_sigma : float
        Sparsity weight of the coding in units of the frame's noise: ``lam =
        lam_sigma * sigma_EPI``, the standard deviation of an atom's
        correlation with the EPIs' photon and read noise
        (:func:`lfmloc.localize.detect.epi_noise`). Default 10. A weight
        tied to the noise, not to the frame's brightest response, lets a
        bright cell not hide dim ones: on the HyLFM bead image (real, beads
        from 1e4 to 1e7 photons) ``0.02 lambda_max`` was 170 sigma. On the
        1024 px scattering frame (25 cells, 2e4-1e5 photons) 10 sigma with
        ``detect_sigma`` 10 found every cell from 44 candidates in 20 s; 6
        and 3 gave 122 candidates, 14 of them accepted background blobs,
        in 67 s.
    lam_rel : float or None
        Instead, the weight relative to ``lambda_max`` (the largest weight
        that still gives a non-zero code): the paper's choice and lfmloc
        0.1's (0.02). Default None (use ``lam_sigma``).
    csc_tol, csc_max_iter : float, int
        Stopping rule of the ADMM solver (:func:`lfmloc.localize.csc.cbpdn`):
        relative residuals below ``csc_tol`` or ``csc_max_iter`` iterations.
        Defaults 1e-3 and 300: the objective is within 1e-3 of its optimum
        after 100-250 iterations on EPIs of the paper's optics.
    detect_sigma : float or None
        A candidate needs at least ``detect_sigma * sigma_EPI / median(norms)``
        photons in its coefficients (the noise-equivalent photons of one
        atom). Default None: 4 with the fit (``refine``), chosen for dim
        cells, where the fit's significance (``min_snr``) and the blob test of
        :mod:`lfmloc.localize.accept` decide what is a cell; 10 without it,
        where the detection is the result. Measured on experiment 8's clear
        1024 px frame (9 cells of 3e3 detected photons, fitted ``score``
        32-35): 10 found none, 5 found 8, 4 and 3 all 9 in each of 3 noise
        draws, at the Cramer-Rao bound (0.10 / 0.10 / 0.21 um against 0.11 /
        0.11 / 0.18). On the headline's two 1024 px scattering frames (50
        cells): recall 1.00 and precision 1.00 with 4, 0.96 and 1.00 with 10,
        at 42 against 28 s per frame; clear frames take the same time either
        way. Lower values let background blobs become candidates; the blob
        test rejects them (none accepted over 30 noise seeds of the small
        scattering frame of tests/test_localize.py, with 3 or 4). Without the
        fit, 4 lowered the precision of detection alone on experiment 3's
        frames (ball atoms 0.79 -> 0.71), hence 10 there.
    threshold : float or None
        Also a relative threshold: candidates' scores above this fraction of
        the strongest (the paper's configuration, 0.25). Default None.
    detect_rounds : int
        Detection rounds: each later round codes the residual of the cells
        accepted so far (what they did not explain) and fits every cell again
        with the new candidates; it stops early when a round adds no cell.
        Default 1. In a dense field (HyLFM beads, real) 1 -> 3 rounds found
        290 -> 427 beads; on a scattering frame the later rounds fit the
        background's structure (163 accepted for 25 cells before
        ``min_blob_delta``), at five times the time.
    refine : bool
        Fit every candidate's (x, y, z) continuously with the forward model
        (default). False reports the paper's positions on the lenslet and
        depth grids (5 um laterally for the paper's optics).
    refine_passes : int
        Passes over the cells, brightest first, each with the others' fitted
        light subtracted; passes after the first refit only the plausible
        cells whose windows overlap another's. Default 2.
    min_snr : float
        A fitted cell is kept when its brightness is at least ``min_snr``
        standard errors (the ``score`` column). Default 25, chosen with
        ``min_explained`` on the 1024 and 2048 px frames (clear and
        scattering) to keep every cell and drop background blobs.
    min_explained : float
        ... and when it explains at least this fraction of the weighted
        variation of the light around it (beyond the noise; see
        :mod:`lfmloc.localize.accept`). Default 0.75: background blobs gave
        0.5-0.66, cells at any depth 0.77-0.99 on the frames examined.
    min_blob_delta : float or None
        ... and, if given, when it explains its window better than a diffuse
        blob of light would (:attr:`lfmloc.localize.fit.CellFit.blob_delta`,
        the difference of the two chi-squares in units of the reduced
        chi-square, must be above this; 0: the cell must beat the blob).
        Default None (not applied). With ``lam_sigma`` 6, ``detect_sigma`` 3
        on the scattering frame every accepted background blob was below
        -3800 and 24 of 25 cells above +3800 (one at -140); but cells larger
        than r* look like blobs to an r* ball (radius-10 um cells: 5 of 16
        below 0), and at the defaults the scattering frame has no accepted
        blob to remove. Use 0 with point sources (beads) and several
        ``detect_rounds``.
    small_radius_um : float or None
        A significant fit that the r* ball explains poorly is tried again
        as a ball of this radius (um) and the better explained kept. Default
        2: a 5 um ball explains only 28 % of an in-focus cell of radius
        1 um; radius-1 and 3 um cells are then found within 0.15 um
        (experiment 6). None fits r* only; it must be below ``radius_um``.
        With a fitted radius (``radius_range_rel``) the second try is made
        only when ``small_radius_um`` is below the range (by default it is
        the range's lower end, so the radius fit covers it).
    radius_range_rel : (float, float) or None
        The cell's radius is a fourth fitted parameter, bounded to this range
        relative to ``r*`` (default 0.4 to 1.6: 2 to 8 um for r* = 5). The
        source is interpolated linearly in the radius between ball stacks at
        ``r*`` and evenly spaced radii out to the bounds (at most
        ``radius_step_rel * r*`` apart; 2, 5 and 8 um by default). A cell
        whose size differs from r* otherwise biases the fit: on
        benchmarks/bench_mismatch.py's frames (docs/benchmarks.md) cells of
        radius 8 um had a lateral RMSE of 0.4 um and radius-10 um cells
        split into two fits (precision 0.84) with a fixed 5 um ball. The
        fitted radius is the ``model_radius_um`` column; it is a size
        estimate good to about 0.5 um for cells well above the noise, not a
        segmentation. One more ball stack to build for a new instrument
        (8 um: about a third of the one-time build). None fits the fixed
        ``r*`` (and the small ball); point sources (``radius_um`` 0) are
        never given a radius.
    radius_step_rel : float
        The largest spacing of the radius stacks, relative to ``r*``.
        Default 0.6 (3 um for r* = 5): a ball of any radius between two
        stacks 3 um apart is their mixture to within 5-8 % relative L2 of
        its light field, against 15-60 % for the nearer stack alone (paper's
        optics, 15 um deep).
    merge_um : float
        A fit that lands within this distance (um, 3D) of a brighter one is
        the same cell and is dropped. Default 6, a little over a cell's
        radius.
    """

    kind: str = "ball"
    radius_um: float = 5.0
    depth_min_um: float = -60.0
    depth_max_um: float = 60.0
    depth_step_um: float = 1.0
    purify: str = "highpass"
    purify_rank: int = 1
    highpass_sigma_um: float = 10.0
    epis: str = "both"
    lam_sigma: float = 10.0
    lam_rel: float | None = None
    csc_tol: float = 1e-3
    csc_max_iter: int = 300
    detect_sigma: float | None = None
    threshold: float | None = None
    detect_rounds: int = 1
    refine: bool = True
    refine_passes: int = 2
    min_snr: float = 25.0
    min_explained: float = 0.75
    min_blob_delta: float | None = None
    small_radius_um: float | None = 2.0
    radius_range_rel: tuple[float, float] | None = (0.4, 1.6)
    radius_step_rel: float = 0.6
    merge_um: float = 6.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("kind", "purify", "epis", "refine", "radius_range_rel"):
                continue
            if v is None:
                if f.name in _OPTIONAL:
                    continue
                raise InputError(f"setting {f.name} = None: give a number")
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise InputError(f"setting {f.name} = {v!r} must be a number")
            if not math.isfinite(float(v)):
                raise InputError(f"setting {f.name} = {v} must be finite")
        if self.kind not in dictionary.KINDS:
            raise InputError(f"kind = {self.kind!r} must be one of {', '.join(dictionary.KINDS)}")
        if self.purify not in PURIFY:
            raise InputError(f"purify = {self.purify!r} must be one of {', '.join(PURIFY)}")
        if self.epis not in EPIS:
            raise InputError(f"epis = {self.epis!r} must be one of {', '.join(EPIS)}")
        if not self.depth_min_um < self.depth_max_um:
            raise InputError(
                f"depth range [{self.depth_min_um:g}, {self.depth_max_um:g}] um must have min < max"
            )
        if not self.depth_step_um > 0:
            raise InputError(f"depth_step_um = {self.depth_step_um:g} must be > 0")
        n = (self.depth_max_um - self.depth_min_um) / self.depth_step_um
        if abs(n - round(n)) > 1e-6:
            raise InputError(
                f"depths {self.depth_min_um:g}..{self.depth_max_um:g} um are not a whole number "
                f"of {self.depth_step_um:g} um steps"
            )
        if round(n) + 1 > MAX_DEPTHS:
            raise InputError(
                f"{round(n) + 1} depth planes ({self.depth_min_um:g}..{self.depth_max_um:g} um "
                f"every {self.depth_step_um:g} um) is more than {MAX_DEPTHS}; use a narrower "
                "range or a larger step"
            )
        if not self.radius_um >= 0:
            raise InputError(f"radius_um = {self.radius_um:g} must be >= 0 (0: point sources)")
        if self.kind == "ball" and self.radius_um == 0:
            raise InputError("radius_um = 0 is a point source: use kind='point' (--kind point)")
        if self.small_radius_um is not None and not 0 <= self.small_radius_um < self.radius_um:
            raise InputError(
                f"small_radius_um = {self.small_radius_um:g} must be >= 0 and below radius_um "
                f"= {self.radius_um:g} (or None to fit r* only)"
            )
        rng = self.radius_range_rel
        if rng is not None:
            ok = isinstance(rng, tuple | list) and len(rng) == 2
            ok = ok and all(
                not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)
                and math.isfinite(float(v)) for v in rng
            )  # fmt: skip
            if not ok or not 0 < float(rng[0]) <= 1.0 <= float(rng[1]) or rng[0] == rng[1]:
                raise InputError(
                    f"radius_range_rel = {rng!r} must be (low, high) with 0 < low <= 1 <= high "
                    "and low < high (relative to radius_um), or None for a fixed radius"
                )
            object.__setattr__(self, "radius_range_rel", (float(rng[0]), float(rng[1])))
        if not self.radius_step_rel > 0:
            raise InputError(f"radius_step_rel = {self.radius_step_rel:g} must be > 0")
        if self.lam_rel is not None and not 0 < self.lam_rel < 1:
            raise InputError(f"lam_rel = {self.lam_rel:g} must be in (0, 1)")
        if not self.lam_sigma > 0:
            raise InputError(f"lam_sigma = {self.lam_sigma:g} must be > 0")
        if self.detect_sigma is not None and not self.detect_sigma >= 0:
            raise InputError(f"detect_sigma = {self.detect_sigma:g} must be >= 0")
        if self.threshold is not None and not 0 < self.threshold < 1:
            raise InputError(f"threshold = {self.threshold:g} must be in (0, 1)")
        if not self.highpass_sigma_um > 0:
            raise InputError(f"highpass_sigma_um = {self.highpass_sigma_um:g} must be > 0")
        for name in ("purify_rank", "csc_max_iter", "refine_passes", "detect_rounds"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise InputError(f"{name} = {v!r} must be a positive integer")
        if not self.csc_tol > 0:
            raise InputError(f"csc_tol = {self.csc_tol:g} must be > 0")
        if not 0 <= self.min_explained <= 1:
            raise InputError(f"min_explained = {self.min_explained:g} must be in [0, 1]")
        if not self.min_snr >= 0 or not self.merge_um >= 0:
            raise InputError("min_snr and merge_um must be >= 0")

    @property
    def depths_um(self) -> np.ndarray:
        """The depth grid (um)."""
        n = int(round((self.depth_max_um - self.depth_min_um) / self.depth_step_um))
        return self.depth_min_um + np.arange(n + 1) * self.depth_step_um

    @property
    def fit_radius_um(self) -> float:
        """Radius of the fit's model (um): ``radius_um`` (r*; 0 for points)."""
        return float(self.radius_um)

    @property
    def radius_nodes_um(self) -> tuple[float, ...]:
        """Radii (um) of the ball stacks the fitted radius is interpolated between,
        increasing, ``radius_um`` among them; ``()`` when the radius is not fitted
        (``radius_range_rel`` None, or points).

        >>> Settings().radius_nodes_um
        (2.0, 5.0, 8.0)
        >>> Settings(radius_range_rel=(0.4, 2.2)).radius_nodes_um
        (2.0, 5.0, 8.0, 11.0)
        """
        r = float(self.radius_um)
        if self.radius_range_rel is None or r == 0:
            return ()
        lo, hi = (r * v for v in self.radius_range_rel)
        step = self.radius_step_rel * r
        n_lo = math.ceil((r - lo) / step - 1e-9) if r > lo else 0
        n_hi = math.ceil((hi - r) / step - 1e-9) if hi > r else 0
        below = [r - (r - lo) * k / n_lo for k in range(n_lo, 0, -1)] if n_lo else []
        above = [r + (hi - r) * k / n_hi for k in range(1, n_hi + 1)] if n_hi else []
        return tuple(round(v, 6) for v in below + [r] + above)

    @property
    def fits_radius(self) -> bool:
        """Whether the fit has the cell's radius as a fourth parameter."""
        return len(self.radius_nodes_um) > 1

    @property
    def max_radius_um(self) -> float:
        """The largest radius a fit may use (um): the models must reach depths this far
        beyond the depth range."""
        return max((float(self.radius_um), *self.radius_nodes_um))

    @property
    def detect_sigma_used(self) -> float:
        """``detect_sigma``, or its default: :data:`DETECT_SIGMA_FIT` with the fit,
        :data:`DETECT_SIGMA_NO_FIT` without it.

        >>> Settings().detect_sigma_used, Settings(refine=False).detect_sigma_used
        (4.0, 10.0)
        """
        if self.detect_sigma is not None:
            return float(self.detect_sigma)
        return DETECT_SIGMA_FIT if self.refine else DETECT_SIGMA_NO_FIT

    def model_fields(self) -> dict:
        """The fields the prepared models depend on (:data:`MODEL_FIELDS`)."""
        return {k: getattr(self, k) for k in MODEL_FIELDS}

    def to_dict(self) -> dict:
        return asdict(self)


#: Settings that may be None (not applied, or the alternative is used).
_OPTIONAL = ("lam_rel", "threshold", "small_radius_um", "min_blob_delta", "detect_sigma")


def paper_settings(**changes) -> Settings:
    """Song et al. 2020: ball atoms, rank-1 SVD, horizontal EPIs, a sparsity weight and a
    detection threshold relative to the frame's strongest response, positions on the grids.

    >>> paper_settings().purify, paper_settings().refine
    ('svd', False)
    """
    base = Settings(kind="ball", purify="svd", epis="horizontal", refine=False, threshold=0.25,
                    lam_rel=0.02, detect_sigma=0.0, detect_rounds=1)  # fmt: skip
    return replace(base, **changes)
