"""From a raw light-field frame to one 3D position per cell (method.md sections 4 to 6).

The pipeline, per frame:

1. ``photons = camera.to_photons(raw)``, checked (:func:`check_frame`), and
   rectified into ``L[i, j, k, l]`` on the calibrated lenslet grid
   (:func:`lfmloc.decode.lightfield.rectify`); a grid that does not fit the
   frame is refused (:func:`check_structure`).
2. Purification removes the scattered background (default: each view minus
   its 10 um Gaussian smoothing; the paper's rank-1 SVD is an option;
   :mod:`lfmloc.decode.purify`).
3. The EPIs are coded against the depth dictionary and the coefficients
   clustered into candidates (:mod:`lfmloc.localize.detect`).
4. Each candidate's ``(x, y, z)`` is fitted continuously to the decoded
   light field with the wave-optics model (:mod:`lfmloc.localize.fit`,
   :mod:`lfmloc.localize.refine`), and the fits that are cells are kept
   (:mod:`lfmloc.localize.accept`).

The models (dictionary, the fit's source stacks) are built once per
instrument by :func:`lfmloc.localize.prepare`. Positions are returned in the
sensor frame of the conventions (x along columns, y along rows, origin at
the sensor centre, um; z > 0 deeper).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .._checks import require_array, require_type
from ..camera import Camera, CameraWarning, check_offset
from ..decode import purify
from ..decode.grid import LensletGrid, sensor_px_to_specimen
from ..decode.lightfield import LightField, rectify
from ..errors import InputError
from ..parallel import one_blas_thread
from .accept import accept, count_at_depth_edge
from .detect import Candidates, code_epis, detect, epi_noise, epi_signals
from .dictionary import Dictionary
from .explain import FrameModel, frame_model, split_aperture
from .fit import CellFit
from .models import Models
from .refine import lenslet_index_to_um, refine
from .settings import Settings, round_adds_enough

__all__ = [
    "Localization",
    "localize",
    "localize_lightfield",
    "check_frame",
    "check_structure",
    "CameraWarning",
]

_COLUMNS = ("x_um", "y_um", "z_um", "brightness", "score")
_SIG_COLUMNS = ("x_sig_um", "y_sig_um", "z_sig_um", "brightness_sig")
_SPLIT_COLUMNS = ("split_x_um", "split_y_um", "split_z_um")


@dataclass(eq=False)
class Localization:
    """Cells found in one frame, brightest first.

    Attributes
    ----------
    x_um, y_um, z_um : ndarray, shape (n,)
        Sensor-frame positions (um).
    brightness : ndarray, shape (n,)
        Detected (ballistic) photons of each cell.
    score : ndarray, shape (n,)
        Significance: fitted brightness over its standard error (with the
        fit), or the detection score relative to the strongest (without).
    x_sig_um, y_sig_um, z_sig_um, brightness_sig : ndarray or None, shape (n,)
        Standard errors from the fit's covariance (None without the fit);
        ``z_sig_um`` with the instrument's shared depth error added
        (:meth:`lfmloc.optics.Microscope.depth_sigma_um`: the fit's alone is
        ``z_sig_fit_um``).
    z_sig_fit_um : ndarray or None, shape (n,)
        The fit's own standard error of ``z`` (um), without the shared depth
        error: for differences between cells of one frame and for comparison
        with the split-aperture disagreement (not a ``cells.csv`` column).
    explained : ndarray or None, shape (n,)
        Fraction of the light's variation around each cell that the cell
        explains (with the fit).
    model_radius_um : ndarray or None, shape (n,)
        Radius of the model each cell was fitted with (um): the fitted radius
        (``Settings.radius_range_rel``), else ``radius_um`` (r*), or
        ``small_radius_um`` where the small ball explained it better.
    radius_sig_um : ndarray or None, shape (n,)
        Standard error of the fitted radius (um; NaN where it was held).
    settings : Settings
    timings_s : dict
        Seconds per stage.
    csc_info : dict
        The coding's ``lam``, iterations and convergence.
    lightfield, foreground : LightField or None
        The decoded and the purified light field (``keep_intermediate``).
    coef_h, coef_v : ndarray or None, shape (K, L, M)
        Coefficient volumes (photons) of the horizontal and vertical EPIs
        (``keep_intermediate``).
    candidates : Candidates or None
        The detection's candidates (``keep_intermediate``).
    fits : list of CellFit or None
        The accepted fits, with their models (``keep_intermediate``).
    dictionary : Dictionary or None
        The atoms (``keep_intermediate``).
    correlation : dict
        Pearson correlation of the decoded frame with the fitted light of the reported
        cells (``"cells"``) and with the cells plus a smooth background
        (``"cells_and_background"``; :mod:`lfmloc.localize.explain`), with the fit.
    split_x_um, split_y_um, split_z_um : ndarray or None, shape (n,)
        Half the disagreement between fits from the two halves of the aperture: a
        truth-free estimate of each cell's error (``split=True``); each half has half
        the light and a one-sided view, so it overstates a full fit's error.
    split_normalised : ndarray or None, shape (n, 3)
        The two halves' disagreement over its expected spread from their own standard
        errors: about unit rms when the model fits the instrument.
    frame_model : FrameModel or None
        The model of the answer on the rectified image (``keep_intermediate``).
    """

    x_um: np.ndarray
    y_um: np.ndarray
    z_um: np.ndarray
    brightness: np.ndarray
    score: np.ndarray
    settings: Settings
    x_sig_um: np.ndarray | None = None
    y_sig_um: np.ndarray | None = None
    z_sig_um: np.ndarray | None = None
    brightness_sig: np.ndarray | None = None
    z_sig_fit_um: np.ndarray | None = None
    explained: np.ndarray | None = None
    model_radius_um: np.ndarray | None = None
    radius_sig_um: np.ndarray | None = None
    timings_s: dict = field(default_factory=dict)
    csc_info: dict = field(default_factory=dict)
    lightfield: LightField | None = None
    foreground: LightField | None = None
    coef_h: np.ndarray | None = None
    coef_v: np.ndarray | None = None
    candidates: Candidates | None = None
    fits: list[CellFit] | None = None
    dictionary: Dictionary | None = None
    correlation: dict = field(default_factory=dict)
    split_x_um: np.ndarray | None = None
    split_y_um: np.ndarray | None = None
    split_z_um: np.ndarray | None = None
    split_normalised: np.ndarray | None = None
    frame_model: FrameModel | None = None

    def __len__(self) -> int:
        return len(self.x_um)

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) array of (x, y, z) in um."""
        return np.column_stack([self.x_um, self.y_um, self.z_um])

    def table(self) -> dict[str, np.ndarray]:
        """The columns of ``cells.csv``: position, brightness, score (and standard errors,
        the fitted fraction explained and the model radius, with its standard error where
        it is fitted, with the fit)."""
        out = {c: getattr(self, c) for c in _COLUMNS}
        if self.x_sig_um is not None:
            out.update({c: getattr(self, c) for c in _SIG_COLUMNS})
            out["explained"] = self.explained
            out["model_radius_um"] = self.model_radius_um
            if self.settings.fits_radius and self.radius_sig_um is not None:
                out["radius_sig_um"] = self.radius_sig_um
        if self.split_x_um is not None:
            out.update({c: getattr(self, c) for c in _SPLIT_COLUMNS})
        return out


# ----------------------------------------------------------------------------- input checks
def check_frame(raw: np.ndarray, camera: Camera) -> np.ndarray:
    """Refuse frames no localization can use; return detected photons (float32).

    A frame must be 2-D, real, finite, not all zero, not uniform, not more
    than 1 % saturated (at ``camera.max_adu``, or the integer dtype's maximum
    if lower), and mostly above the camera offset.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise InputError(f"the frame has shape {raw.shape}; expected one 2-D frame (rows, cols)")
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise InputError(f"the frame has dtype {raw.dtype}; expected integer or real pixels")
    if raw.size == 0:
        raise InputError("the frame is empty")
    if np.issubdtype(raw.dtype, np.floating) and not np.all(np.isfinite(raw)):
        raise InputError("the frame contains NaN or infinite pixels; fix or drop the frame")
    lo, hi = float(raw.min()), float(raw.max())
    if hi == lo == 0:
        raise InputError("the frame is all zero; nothing to localize")
    if hi <= 0:
        raise InputError(
            f"the frame has no positive pixels (max {hi:g}); is it offset-subtracted twice?"
        )
    if hi == lo:
        raise InputError(f"the frame is uniform ({hi:g} everywhere); nothing to localize")
    sat = float(camera.max_adu)
    if np.issubdtype(raw.dtype, np.integer):
        sat = min(sat, float(np.iinfo(raw.dtype).max))
    if hi >= sat and np.mean(raw >= sat) > 0.01:
        raise InputError(
            f"{100 * np.mean(raw >= sat):.1f} % of the pixels are saturated ({sat:g} ADU); "
            "lower the exposure or the excitation"
        )
    check_offset(raw, camera)
    return camera.to_photons(raw)


def check_structure(lf: LightField, max_ratio: float = 0.5) -> None:
    """Refuse a light field whose micro-images do not show the pupil.

    On the right grid, light reaches a micro-image only inside the image of
    the objective's pupil (a disc filling 80 % of the lenslet for the paper);
    the corners outside it stay dark. With no lenslet structure or a grid that
    does not fit the image, the mean micro-image's corners are about as
    bright as its centre, both as they are and above the mean micro-image's
    darkest 5 % (a uniform pedestal: stray light, or an offset error of either
    sign). A frame is refused only when both say so: the pedestal-free test
    alone would call a dim frame structureless (its darkest 5 % is noise,
    against a faint pupil: 3e3-photon cells), the plain one a frame whose
    offset was given too high.
    """
    n = lf.n_angular
    prof = lf.data[:, :, lf.mask].mean(axis=2)
    c = (n - 1) / 2.0
    ii, jj = np.meshgrid(np.arange(n) - c, np.arange(n) - c, indexing="ij")
    rad = np.hypot(ii, jj) / (n / 2.0)
    fill = min(lf.optics.micro_image_fill, 1.0)
    inner_raw = float(prof[rad <= 0.6 * fill].mean())
    outer_raw = float(prof[rad >= min(fill + 0.25, 1.3)].mean())
    floor = float(np.percentile(prof, 5))
    inner, outer = inner_raw - floor, outer_raw - floor
    if not (inner > 0 or inner_raw > 0):
        raise InputError(
            "the micro-images hold no light inside the pupil; check the grid, the camera "
            "offset and the optics"
        )
    flat = not inner > 0 or outer > max_ratio * inner
    flat_raw = not inner_raw > 0 or outer_raw > max_ratio * inner_raw
    if flat and flat_raw:
        ratio = outer / inner if inner > 0 else outer_raw / inner_raw
        raise InputError(
            f"the frame shows no micro-images on this grid (corners {ratio:.0%} as "
            "bright as the pupil); check the grid or white image, and the camera offset"
        )


# ----------------------------------------------------------------------------- the pipeline
def _purified(lf: LightField, settings: Settings) -> LightField:
    if settings.purify == "svd":
        return purify.purify_svd(lf, rank=settings.purify_rank)[0]
    if settings.purify == "rpca":
        return purify.purify_rpca(lf)[0]
    if settings.purify == "highpass":
        return purify.purify_highpass(lf, settings.highpass_sigma_um)[0]
    if settings.purify == "svd+highpass":
        fg = purify.purify_svd(lf, rank=settings.purify_rank)[0]
        return purify.purify_highpass(fg, settings.highpass_sigma_um)[0]
    return lf


def _as_candidates(lf: LightField, fits: list[CellFit]) -> Candidates:
    """Accepted fits as candidates (fractional light-field lenslet indices), to refit."""
    p = lf.optics.lenslet_pitch_specimen_um
    return Candidates(
        np.array([f.y_lenslet_um / p - lf.first_lenslet[0] for f in fits]),
        np.array([f.x_lenslet_um / p - lf.first_lenslet[1] for f in fits]),
        np.array([f.z_um for f in fits]),
        np.ones(len(fits)),
        np.array([f.brightness for f in fits]),
    )


def _new_candidates(lf: LightField, fits: list[CellFit], candidates) -> Candidates:
    """Candidates in what the accepted cells leave unexplained, away from those cells."""
    fm = frame_model(lf, fits)
    resid = LightField.from_rectified_image(
        fm.data - fm.cells, lf.n_angular, lf.optics, lf.grid, lf.first_lenslet, lf.mask
    )
    new = candidates(resid)[3]
    if not len(new) or not fits:
        return new
    known = _as_candidates(lf, fits)
    d_lat = np.hypot(
        new.row_lenslet[:, None] - known.row_lenslet[None],
        new.col_lenslet[:, None] - known.col_lenslet[None],
    )
    d_z = np.abs(new.z_um[:, None] - known.z_um[None])
    far = ~np.any((d_lat < 1.0) & (d_z < 6.0), axis=1)  # not a known cell's own residue
    return new.take(far)


def _lenslet_um_to_sensor(lf: LightField, x_l: np.ndarray, y_l: np.ndarray):
    p = lf.optics.lenslet_pitch_specimen_um
    r, c = lf.grid.lenslet_to_sensor(np.asarray(y_l) / p, np.asarray(x_l) / p)
    return sensor_px_to_specimen(lf.optics, r, c)


def localize_lightfield(
    lf: LightField,
    models: Models,
    camera: Camera,
    *,
    settings: Settings | None = None,
    progress: bool = False,
    keep_intermediate: bool = False,
    split: bool = False,
) -> Localization:
    """Localize cells in a decoded light field (steps 2 to 4 of the module docstring).

    ``settings`` default to those the models were prepared with; others may
    change anything but :data:`~lfmloc.localize.settings.MODEL_FIELDS`.
    ``split``: also fit each cell from the two halves of the aperture
    (:func:`lfmloc.localize.explain.split_aperture`; doubles the fit's time).
    """
    settings = models.settings if settings is None else settings
    models.check(lf.optics, settings)
    with one_blas_thread():
        return _localize_lightfield(
            lf, models, camera, settings, progress, keep_intermediate, split
        )


def _localize_lightfield(lf, models, camera, settings, progress, keep, split) -> Localization:
    dic = models.dictionary
    check_structure(lf)
    if dic.atoms.shape[1] != lf.n_angular:
        raise InputError(
            f"the dictionary has {dic.atoms.shape[1]} angular samples but the light field "
            f"{lf.n_angular}; build the dictionary for these optics"
        )
    timings: dict[str, float] = {"purify": 0.0, "csc": 0.0, "detect": 0.0, "refine": 0.0}
    sigma = epi_noise(lf, camera.read_variance_photons)
    lam = None if settings.lam_rel is not None else settings.lam_sigma * sigma
    min_photons = (
        settings.detect_sigma_used
        * sigma
        / float(np.median(np.where(dic.norms > 0, dic.norms, 1.0)))
    )

    def candidates(field: LightField):
        t = time.perf_counter()
        fg = _purified(field, settings)
        timings["purify"] += time.perf_counter() - t
        t = time.perf_counter()
        sh, sv = epi_signals(fg.data)
        batches = [sh] if settings.epis == "horizontal" else [sh, sv]
        coefs, info = code_epis(
            batches, dic, lam, settings.lam_rel, settings.csc_tol, settings.csc_max_iter
        )
        ch = coefs[0]  # (K, L, M)
        cv = coefs[1].transpose(1, 0, 2) if len(coefs) > 1 else None  # (L, K, M) -> (K, L, M)
        timings["csc"] += time.perf_counter() - t
        t = time.perf_counter()
        cands = detect(ch, cv, dic.depths_um, settings.threshold, min_photons)
        timings["detect"] += time.perf_counter() - t
        return fg, ch, cv, cands, info

    fg, coef_h, coef_v, cands, info = candidates(lf)
    info["sigma_epi"] = sigma
    info["rounds"] = 1
    t = time.perf_counter()
    fits = None
    if settings.refine:
        read = camera.read_variance_photons
        refined = refine(lf, cands, models, settings, read, progress) if len(cands) else []
        fits = accept(refined, settings) if len(cands) else []
        for _ in range(1, settings.detect_rounds):
            if not fits:
                break
            timings["refine"] += time.perf_counter() - t
            try:
                new = _new_candidates(lf, fits, candidates)
            except InputError:  # nothing left in the residual that any atom responds to
                new = Candidates.empty()
            t = time.perf_counter()
            if not len(new):
                break
            info["rounds"] += 1
            known = _as_candidates(lf, fits)
            both = Candidates(
                *(
                    np.r_[getattr(known, f), getattr(new, f)]
                    for f in ("row_lenslet", "col_lenslet", "z_um", "score_rel", "brightness")
                )
            )
            again = refine(lf, both, models, settings, read, progress)
            more = accept(again, settings)
            if len(more) <= len(fits):  # the round found nothing more: keep what was found
                break
            enough = round_adds_enough(len(fits), len(more))
            fits, refined = more, again
            if not enough:  # the next round would add less still
                break
        info["at_depth_edge"] = count_at_depth_edge(refined, settings)
        xl = np.array([f.x_lenslet_um for f in fits])
        yl = np.array([f.y_lenslet_um for f in fits])
        x, y = _lenslet_um_to_sensor(lf, xl, yl)
        z_fit = np.array([f.z_um for f in fits])
        res = Localization(
            np.asarray(x, float),
            np.asarray(y, float),
            z_fit,
            np.array([f.brightness for f in fits]),
            np.array([f.snr for f in fits]),
            settings,
            x_sig_um=np.array([f.x_sig_um for f in fits]),
            y_sig_um=np.array([f.y_sig_um for f in fits]),
            # the instrument's shared depth error, which no fit to the frame can see
            z_sig_um=lf.optics.depth_sigma_um(z_fit, [f.z_sig_um for f in fits]),
            brightness_sig=np.array([f.brightness_sig for f in fits]),
            z_sig_fit_um=np.array([f.z_sig_um for f in fits]),
            explained=np.array([f.explained for f in fits]),
            model_radius_um=np.array([f.radius_um for f in fits]),
            radius_sig_um=np.array([f.radius_sig_um for f in fits]),
        )
        fm = frame_model(lf, fits)
        res.correlation = fm.correlations()
        if keep:
            res.frame_model = fm
        if split and not fits:
            res.split_x_um = res.split_y_um = res.split_z_um = np.zeros(0)
            res.split_normalised = np.zeros((0, 3))
        elif split:
            sp = split_aperture(lf, fits, models, camera.read_variance_photons)
            xa, ya = _lenslet_um_to_sensor(lf, sp.half_a[:, 0], sp.half_a[:, 1])
            xb, yb = _lenslet_um_to_sensor(lf, sp.half_b[:, 0], sp.half_b[:, 1])
            res.split_x_um = 0.5 * (np.asarray(xa) - np.asarray(xb))
            res.split_y_um = 0.5 * (np.asarray(ya) - np.asarray(yb))
            res.split_z_um = 0.5 * (sp.half_a[:, 2] - sp.half_b[:, 2])
            res.split_normalised = sp.normalised
    else:
        # the paper's positions: coefficient-weighted centroids on the lenslet and depth grids
        xl, yl = lenslet_index_to_um(lf, cands.row_lenslet, cands.col_lenslet)
        x, y = _lenslet_um_to_sensor(lf, xl, yl)
        order = np.argsort(-cands.brightness, kind="stable")
        res = Localization(
            np.asarray(x, float)[order],
            np.asarray(y, float)[order],
            cands.z_um[order],
            cands.brightness[order],
            cands.score_rel[order],
            settings,
        )
    timings["refine"] += time.perf_counter() - t
    res.timings_s = timings
    res.csc_info = info
    if keep:
        res.lightfield, res.foreground = lf, fg
        res.coef_h, res.coef_v, res.candidates = coef_h, coef_v, cands
        res.fits, res.dictionary = fits, dic
    return res


def localize(
    raw: np.ndarray,
    models: Models,
    grid: LensletGrid,
    camera: Camera,
    *,
    settings: Settings | None = None,
    progress: bool = False,
    keep_intermediate: bool = False,
    split: bool = False,
) -> Localization:
    """Localize the cells in one raw frame.

    Parameters
    ----------
    raw : ndarray, shape (rows, cols)
        Camera frame in ADU.
    models : Models
        From :func:`lfmloc.localize.prepare` (once per instrument and settings).
    grid : LensletGrid
        The lenslet grid on this sensor (:func:`lfmloc.decode.calibrate.calibrate_grid`).
    camera : Camera
        Turns ADU into photons and sets the read noise and saturation. For
        real data give your camera's values: :class:`~lfmloc.camera.Camera`'s
        defaults are the simulator's.
    settings : Settings, optional
        Default: those the models were prepared with.
    progress : bool
        Progress bars.
    keep_intermediate : bool
        Keep the light fields, coefficients, candidates, fits and the frame
        model in the result (for figures; memory grows with the frame).
    split : bool
        Also fit every cell from each half of the aperture, for a truth-free
        error estimate (:mod:`lfmloc.localize.explain`; doubles the fit's time).

    Returns
    -------
    Localization
    """
    require_array(raw, "raw", ndim=2, hint="read a frame with lfmloc.io.read_image(path)")
    require_type(models, Models, "models", "build them with lfmloc.localize.prepare(optics)")
    require_type(
        grid, LensletGrid, "grid", "load it with LensletGrid.from_dict(lfmloc.io.read_json(path))"
    )
    require_type(camera, Camera, "camera", "give a lfmloc.camera.Camera with your camera's values")
    if settings is not None:
        require_type(settings, Settings, "settings", "give a Settings, or None for the models'")
    settings = models.settings if settings is None else settings
    models.check(None, settings)
    t0 = time.perf_counter()
    photons = check_frame(raw, camera)
    if tuple(grid.lenslets) != (0, 0):
        expected = grid.recentred(tuple(photons.shape)).lenslets
        if tuple(expected) != tuple(grid.lenslets):
            raise InputError(
                f"the grid describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but the "
                f"{photons.shape[0]} x {photons.shape[1]} px frame holds {expected[0]} x "
                f"{expected[1]}; calibrate a grid for this sensor (or crop)"
            )
    sized = models.optics.replace(sensor_shape_px=tuple(photons.shape))
    t = time.perf_counter()
    lf = rectify(photons, sized, grid)
    t_rect = time.perf_counter() - t
    res = localize_lightfield(
        lf,
        models,
        camera,
        settings=settings,
        progress=progress,
        keep_intermediate=keep_intermediate,
        split=split,
    )
    res.timings_s = {"rectify": t_rect, **res.timings_s}
    res.timings_s["total"] = time.perf_counter() - t0
    return res


@dataclass(eq=False)
class FrameResult:
    """One frame of a stack: its cells, or why it could not be localized.

    Attributes
    ----------
    index : int
        The frame's index in the stack.
    localization : Localization or None
        The cells (None when the frame failed).
    error : str or None
        The one-line reason a frame was skipped (unreadable, another size, blank,
        saturated, ...); None when it was localized.
    """

    index: int
    localization: Localization | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.localization is not None

    def table(self) -> dict[str, np.ndarray]:
        """``cells.csv``'s rows of this frame with a first ``frame`` column (none for a
        failed frame)."""
        if self.localization is None:
            return {"frame": np.zeros(0, dtype=int)}
        rows = self.localization.table()
        return {"frame": np.full(len(self.localization), self.index), **rows}


def localize_stack(
    frames,
    models: Models,
    grid: LensletGrid,
    camera: Camera,
    *,
    settings: Settings | None = None,
    progress: bool = False,
    keep_first: bool = False,
    split: bool = False,
    skip_failed: bool = True,
):
    """Localize every frame of a stack, one at a time, yielding each as it finishes.

    Parameters
    ----------
    frames : ndarray, shape (frames, rows, cols), or a frame source
        Anything with ``len()`` whose ``[i]`` is a raw frame in ADU, e.g. an
        :class:`lfmloc.io.FrameSource` (read one frame at a time).
    models, grid, camera, settings, split
        As for :func:`localize`.
    progress : bool
        A progress bar over the frames (over the steps of the frame for a stack of one).
    keep_first : bool
        Keep the intermediate results (light field, fits, frame model) of the first frame
        localized (``keep_intermediate`` of :func:`localize`), for figures.
    skip_failed : bool
        A frame that cannot be read or localized (an :class:`~lfmloc.errors.InputError`) is
        yielded with its ``error`` and skipped (default); False raises it.

    Yields
    ------
    FrameResult
        In frame order. The consumer stops the run by not asking for more (``break``, or
        closing the generator).
    """
    n = len(frames)
    index = range(n)
    if progress and n > 1:
        from tqdm import tqdm

        index = tqdm(index, total=n, desc="frames", unit="frame")
    kept = not keep_first
    for f in index:
        try:
            res = localize(
                np.asarray(frames[f]),
                models,
                grid,
                camera,
                settings=settings,
                progress=progress and n == 1,
                keep_intermediate=not kept,
                split=split,
            )
        except InputError as exc:
            if not skip_failed:
                raise
            yield FrameResult(f, None, str(exc))
            continue
        kept = True
        yield FrameResult(f, res)


@dataclass(frozen=True)
class FrameCheck:
    """What :func:`check_before_models` found in a frame that can be localized.

    Attributes
    ----------
    warnings : list of str
        The micro-images do not fill the pitch as the optics predict (a sign of other
        optics, or a relay), one line each.
    darkest_adu : float or None
        The frame's 0.1 percentile (ADU), against which to judge an assumed offset (with
        ``offset_hints``).
    gaps_median_adu : float or None
        The median of the gaps between the micro-images (ADU; stray light makes it an upper
        bound on the offset), where they can be measured (with ``offset_hints``).
    """

    warnings: list[str]
    darkest_adu: float | None = None
    gaps_median_adu: float | None = None


def check_before_models(
    raw: np.ndarray,
    optics,
    grid: LensletGrid,
    camera: Camera,
    *,
    offset_hints: bool = False,
) -> FrameCheck:
    """Refuse a frame no localization can use before the models are built (one-line
    :class:`~lfmloc.errors.InputError`: :func:`check_frame`, :func:`check_structure`), and
    say what looks off about it.

    Parameters
    ----------
    raw : ndarray, shape (rows, cols)
        The frame (ADU).
    optics : Microscope
        Sized to the frame.
    grid : LensletGrid
    camera : Camera
    offset_hints : bool
        Also measure what the frame says about the camera's offset (for an assumed one).
    """
    from ..decode.microimage import check_fill, lightfield_fill

    lf = rectify(check_frame(raw, camera), optics, grid)
    check_structure(lf)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fill = lightfield_fill(lf)
        check_fill(fill, optics, "the data")
    said = [str(w.message) for w in caught]
    if not offset_hints:
        return FrameCheck(said)
    darkest = float(np.percentile(raw, 0.1))
    gaps = None
    try:
        from ..decode.camera_from_data import offset_from_gaps

        gaps = offset_from_gaps(raw, grid, min(fill, 1.0))
    except InputError:
        pass
    return FrameCheck(said, darkest, gaps)
