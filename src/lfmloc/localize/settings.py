"""Every choice of the localization pipeline, with its default and the reason for it."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from ..errors import InputError
from . import dictionary

__all__ = [
    "Settings",
    "paper_settings",
    "CELL_DEFAULTS",
    "POINT_DEFAULTS",
    "ROUND_MIN_GAIN_REL",
    "round_adds_enough",
    "settings_from_options",
    "PURIFY",
    "EPIS",
    "ModelSettings",
    "MODEL_FIELDS",
    "DETECT_SIGMA_FIT",
    "DETECT_SIGMA_NO_FIT",
    "SMALL_RADIUS_UM",
]

#: Purification choices (see :mod:`lfmloc.decode.purify`).
PURIFY = ("svd", "rpca", "highpass", "svd+highpass", "none")
#: Which EPIs are coded.
EPIS = ("both", "horizontal")


@dataclass(frozen=True)
class ModelSettings:
    """What the prepared models (dictionary, the fit's source stacks) are built from: the
    part of :class:`Settings` that needs :func:`lfmloc.localize.prepare` again when it
    changes (:attr:`Settings.model_settings`); the rest of Settings is what a run does
    with them. The fields are Settings' of the same names."""

    kind: str
    radius_um: float
    depth_min_um: float
    depth_max_um: float
    depth_step_um: float
    small_radius_um: float | None
    radius_range_rel: tuple[float, float] | None
    radius_step_rel: float


#: The names of :class:`ModelSettings`' fields.
MODEL_FIELDS = tuple(f.name for f in fields(ModelSettings))
#: The small ball's radius (um) that ``small_radius_um="auto"`` resolves to where it is below
#: ``radius_um``.
SMALL_RADIUS_UM = 2.0
#: The largest number of depth planes a dictionary may have (a sanity bound, 20x the default).
MAX_DEPTHS = 2500
#: Default ``detect_sigma`` with the fit (the fit's tests decide what is a cell) ...
DETECT_SIGMA_FIT = 4.0
#: ... and without it (``refine`` False: the detection is the result).
DETECT_SIGMA_NO_FIT = 10.0
#: What the ``"auto"`` settings resolve to for cells (balls, ``radius_um > 0``) ...
#: (depth range in um, detection rounds, acceptance).
CELL_DEFAULTS = {
    "depth_min_um": -60.0,
    "depth_max_um": 60.0,
    "detect_rounds": 1,
    "min_explained": 0.75,
    "min_blob_delta": None,
}
#: ... and for points (beads: ``kind="point"`` or ``radius_um == 0``). Beads are often far
#: from the native plane (about half of the HyLFM bead field lies beyond +-40 um: see
#: docs/benchmarks/real-data.md) and points are cheap atoms, so their range is twice the
#: cells'. A bead field is crowded: the neighbours' light shares every bead's window, so a
#: bead explains less of it than an isolated cell (0.64 / 0.83 / 0.95, 5th / 50th / 95th
#: percentile on HyLFM), and a point never looks like a diffuse blob, so it must beat one
#: (``min_blob_delta`` 0). Beads hidden by brighter neighbours are found in later rounds.
POINT_DEFAULTS = {
    "depth_min_um": -120.0,
    "depth_max_um": 120.0,
    "detect_rounds": 5,
    "min_explained": 0.6,
    "min_blob_delta": 0.0,
}
#: A detection round that adds fewer cells than this fraction of those found before it ends
#: the rounds: each round codes and fits the whole frame again (about the first round's
#: time), and the cells it would still find are the dimmest, the least certain.
ROUND_MIN_GAIN_REL = 0.05


def round_adds_enough(n_before: int, n_after: int) -> bool:
    """Whether a detection round that took the cells from ``n_before`` to ``n_after`` added
    enough for another round: at least one cell and :data:`ROUND_MIN_GAIN_REL` of
    ``n_before``.

    >>> round_adds_enough(100, 105), round_adds_enough(100, 104), round_adds_enough(3, 4)
    (True, False, True)
    """
    gain = n_after - n_before
    return gain >= 1 and gain >= ROUND_MIN_GAIN_REL * n_before


@dataclass(frozen=True)
class Settings:
    """Options of :func:`lfmloc.localize.localize`.

    The defaults are lfmloc's pipeline; :func:`paper_settings` gives Song et
    al. 2020's. Lengths are in micrometres at the specimen, brightness in
    detected photons. One line of why per option here; the measurements
    behind each default are in ``docs/explanation/defaults.md``.

    Attributes
    ----------
    kind : {"ball", "point", "ray"}
        Atoms of the depth dictionary (:mod:`lfmloc.localize.dictionary`).
        Default ``"ball"``, the paper's: the sparsest codes of the three.
    radius_um : float
        ``r*``, the radius of the ball in the atoms and the fit (um). Default
        5, a 10 um cell body; ``0`` fits point sources (beads, with point or
        ray atoms).
    depth_min_um, depth_max_um, depth_step_um : float
        Depth grid of the atoms and of the fit's source lattice (um, ``z >
        0`` deeper). Default ``"auto"``: -60 to 60 um, the paper's range, for
        cells; -120 to 120 um for points (:data:`POINT_DEFAULTS`); every 1 um.
        The fit is continuous in depth, so the step is not the precision.
    purify : {"highpass", "svd", "rpca", "svd+highpass", "none"}
        Background removal before the coding (:mod:`lfmloc.decode.purify`).
        Default ``"highpass"``: the paper's rank-1 SVD also removes cells
        near focus.
    purify_rank : int
        Rank of the SVD background (``"svd"``). Default 1, the paper's.
    highpass_sigma_um : float
        Width of ``"highpass"``'s smoothing (um). Default 10, twice a cell's
        radius: the cell survives, a background over 25 um or more goes.
    epis : {"both", "horizontal"}
        Code horizontal and vertical EPIs (default: a candidate must respond
        in both, and its row is measured) or horizontal only (the paper).
    lam_sigma : float
        Sparsity weight in units of the frame's noise, ``lam = lam_sigma *
        sigma_EPI`` (:func:`lfmloc.localize.detect.epi_noise`). Default 10:
        tied to the noise, so a bright cell does not hide dim ones.
    lam_rel : float or None
        Instead, the weight relative to ``lambda_max`` (the paper's choice).
        Default None (use ``lam_sigma``).
    csc_tol, csc_max_iter : float, int
        Stopping rule of the ADMM solver (:func:`lfmloc.localize.csc.cbpdn`).
        Defaults 1e-3 and 300: the objective is within 1e-3 of its optimum.
    detect_sigma : float or None
        A candidate's photons over one atom's noise-equivalent photons.
        Default None: :data:`DETECT_SIGMA_FIT` (4) with the fit, which then
        decides what is a cell; :data:`DETECT_SIGMA_NO_FIT` (10) without it.
    threshold : float or None
        Also a threshold relative to the strongest candidate's score (the
        paper's configuration, 0.25). Default None.
    detect_rounds : int
        Detection rounds, each coding the residual of the cells accepted so
        far; the rounds end early when one adds fewer than
        :data:`ROUND_MIN_GAIN_REL` of the cells found before it. Default
        ``"auto"``: 1 for cells (more fit the background's structure on
        scattering frames), up to 5 for points (more find the beads that
        brighter neighbours hide in dense bead fields).
    refine : bool
        Fit every candidate's (x, y, z) continuously with the forward model
        (default); False reports the positions on the lenslet and depth grids.
    refine_passes : int
        Passes over the cells, brightest first, each with the others' light
        subtracted. Default 2.
    min_snr : float
        A fit is kept when its brightness is at least this many standard
        errors (the ``score`` column). Default 25: keeps cells, drops blobs.
    min_explained : float
        ... and when it explains at least this fraction of the light around
        it (:mod:`lfmloc.localize.accept`). Default ``"auto"``: 0.75 for
        cells (blobs gave 0.5-0.66), 0.6 for points (crowded bead fields,
        where points must also beat a blob).
    min_blob_delta : float or None
        ... and, if given, when it beats a diffuse blob by this chi-square
        margin (:attr:`lfmloc.localize.fit.CellFit.blob_delta`). Default
        ``"auto"``: None for cells (cells larger than r* look like blobs), 0
        for points.
    small_radius_um : float, None or "auto"
        A significant fit the r* ball explains poorly is tried again as a
        ball of this radius (um), below ``radius_um``: small cells are found.
        Default ``"auto"``: :data:`SMALL_RADIUS_UM` where that is below
        ``radius_um``, else None (fit r* only); the attribute holds the
        resolved value.
    radius_range_rel : (float, float) or None
        The cell's radius is fitted in this range relative to ``r*`` (default
        0.4 to 1.6), interpolated between ball stacks: a cell of another
        size otherwise biases the fit. None holds it at ``r*``; points have
        no radius.
    radius_step_rel : float
        Largest spacing of those ball stacks relative to ``r*``. Default 0.6:
        a ball between two stacks is their mixture to within 5-8 %.
    merge_um : float
        A fit within this distance (um, 3D) of a brighter one is the same
        cell and is dropped. Default 6, a little over a cell's radius.
    """

    kind: str = "ball"
    radius_um: float = 5.0
    depth_min_um: float | str = "auto"
    depth_max_um: float | str = "auto"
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
    detect_rounds: int | str = "auto"
    refine: bool = True
    refine_passes: int = 2
    min_snr: float = 25.0
    min_explained: float | str = "auto"
    min_blob_delta: float | str | None = "auto"
    small_radius_um: float | str | None = "auto"
    radius_range_rel: tuple[float, float] | None = (0.4, 1.6)
    radius_step_rel: float = 0.6
    merge_um: float = 6.0

    def __post_init__(self) -> None:
        try:
            points = self.kind == "point" or float(self.radius_um) == 0
        except (TypeError, ValueError):
            points = False  # refused below
        for name, value in (POINT_DEFAULTS if points else CELL_DEFAULTS).items():
            given = getattr(self, name)
            if isinstance(given, str):
                if given != "auto":
                    raise InputError(f"{name} = {given!r} must be a number or 'auto'")
                object.__setattr__(self, name, value)
        if isinstance(self.small_radius_um, str):
            if self.small_radius_um != "auto":
                raise InputError(
                    f"small_radius_um = {self.small_radius_um!r} must be a number, None or 'auto'"
                )
            try:
                above = float(self.radius_um) > SMALL_RADIUS_UM
            except (TypeError, ValueError):
                above = False  # refused below
            object.__setattr__(self, "small_radius_um", SMALL_RADIUS_UM if above else None)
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
                not isinstance(v, bool)
                and isinstance(v, int | float | np.integer | np.floating)
                and math.isfinite(float(v))
                for v in rng
            )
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

    @property
    def model_settings(self) -> ModelSettings:
        """What the prepared models are built from (:class:`ModelSettings`)."""
        return ModelSettings(**{k: getattr(self, k) for k in MODEL_FIELDS})

    def model_fields(self) -> dict:
        """The fields the prepared models depend on (:data:`MODEL_FIELDS`), by name."""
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
    >>> paper_settings(radius_um=1.5).small_radius_um is None
    True
    """
    base = dict(
        kind="ball",
        purify="svd",
        epis="horizontal",
        refine=False,
        threshold=0.25,
        lam_rel=0.02,
        detect_sigma=0.0,
        detect_rounds=1,
    )
    return Settings(**{**base, **changes})


def settings_from_options(
    *,
    kind: str | None = None,
    radius_um: float | None = None,
    depths_um: tuple[float, float, float] | None = None,
    paper: bool = False,
    fixed_radius: bool = False,
    **changes,
) -> Settings:
    """The :class:`Settings` of a form or a command line, where what is not given (None)
    takes its default: ``radius_um`` 0 for ``kind="point"`` (points fit points), else
    :class:`Settings`'s; ``depths_um`` as ``(low, high, step)``; ``paper`` starts from
    :func:`paper_settings`; ``fixed_radius`` holds the radius at ``r*``
    (``radius_range_rel`` None). ``changes``: any other field; a None value is not given.

    >>> s = settings_from_options(kind="point", depths_um=(-10.0, 10.0, 1.0))
    >>> s.radius_um, s.small_radius_um, s.radius_nodes_um, s.depth_max_um
    (0.0, None, (), 10.0)
    """
    given = {k: v for k, v in changes.items() if v is not None}
    unknown = sorted(set(given) - {f.name for f in fields(Settings)})
    if unknown:
        raise InputError(
            f"unknown localization setting {unknown[0]!r}; the settings are "
            f"{', '.join(f.name for f in fields(Settings))}"
        )
    if kind is not None:
        given["kind"] = kind
    if radius_um is None:
        radius_um = 0.0 if kind == "point" else Settings.radius_um
    given["radius_um"] = float(radius_um)
    if fixed_radius:
        given["radius_range_rel"] = None
    if depths_um is not None:
        lo, hi, step = (float(v) for v in depths_um)
        given.update(depth_min_um=lo, depth_max_um=hi, depth_step_um=step)
    return paper_settings(**given) if paper else Settings(**given)
