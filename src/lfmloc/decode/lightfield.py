"""Rectification of a raw image into the 4D light field ``L[i, j, k, l]``, views and EPIs.

Axis order, everywhere: ``[i, j, k, l]`` = (angle row, angle col, lenslet row,
lenslet col). ``(i, j)`` is the pixel inside a micro-image (``N x N``, N odd,
the centre pixel ``(N - 1) / 2`` on the lenslet centre); ``(k, l)`` the lenslet.

Rectification resamples the raw image with one affine map per grid (the
lenslet grid of :mod:`lfmloc.decode.grid`) so that every lenslet covers exactly
``N x N`` pixels. Values are scaled to photons per rectified pixel (the camera
pixel is ``pitch / N`` times smaller or larger), the unit of the pixel-level
patterns of :mod:`lfmloc.forward`. Lenslets not wholly on the sensor are kept in
the array but flagged in :attr:`LightField.mask` (their values are zero, never
extrapolated).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from ..errors import InputError
from ..optics import Microscope
from .grid import LensletGrid, sensor_px_to_specimen

__all__ = ["LightField", "rectify", "to_sensor"]


@dataclass(frozen=True, eq=False)
class LightField:
    """A decoded light field with the optics and grid it came from.

    Attributes
    ----------
    data : ndarray, float32, shape (N, N, K, L)
        ``L[i, j, k, l]``, photons per rectified pixel.
    mask : ndarray, bool, shape (K, L)
        True where the lenslet lies wholly on the sensor.
    optics : Microscope
    grid : LensletGrid
    first_lenslet : (int, int)
        Grid index (k, l) of ``data[:, :, 0, 0]``'s lenslet (the grid's
        lenslet (0, 0) is the one nearest the sensor centre).
    """

    data: np.ndarray
    mask: np.ndarray
    optics: Microscope
    grid: LensletGrid
    first_lenslet: tuple[int, int]

    def __post_init__(self) -> None:
        d = self.data
        if d.ndim != 4 or d.shape[0] != d.shape[1] or d.shape[0] % 2 == 0:
            raise InputError(
                f"light field data has shape {d.shape}; expected (N, N, K, L) with N odd"
            )
        if np.shape(self.mask) != d.shape[2:]:
            raise InputError(
                f"mask has shape {np.shape(self.mask)}; expected the lenslet shape {d.shape[2:]}"
            )

    @property
    def n_angular(self) -> int:
        return int(self.data.shape[0])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.data.shape)

    @property
    def um_per_lenslet(self) -> float:
        """Lenslet pitch at the specimen (5 um for the paper)."""
        return self.optics.lenslet_pitch_specimen_um

    @property
    def rad_per_angular_px(self) -> float:
        """Image-side ray angle per rectified pixel behind a lenslet."""
        pitch = float(np.mean(self.grid.pitch_px))
        return self.optics.angular_step_rad * pitch / self.n_angular

    def lenslet_centres_px(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor (row, col) of every lenslet centre, arrays of shape (K, L)."""
        k, l = self._lenslet_indices()
        return self.grid.lenslet_to_sensor(k, l)

    def lenslet_centres_um(self) -> tuple[np.ndarray, np.ndarray]:
        """Specimen (x, y) in um (sensor frame) of every lenslet centre, shape (K, L)."""
        r, c = self.lenslet_centres_px()
        return sensor_px_to_specimen(self.optics, r, c)

    def _lenslet_indices(self) -> tuple[np.ndarray, np.ndarray]:
        kk, ll = self.data.shape[2:]
        return np.meshgrid(
            np.arange(kk) + self.first_lenslet[0],
            np.arange(ll) + self.first_lenslet[1],
            indexing="ij",
        )

    # ------------------------------------------------------------ views and EPIs
    def view(self, i: int, j: int) -> np.ndarray:
        """Sub-aperture image ``L[i, j, :, :]``, shape (K, L)."""
        self._check_angle(i, "i")
        self._check_angle(j, "j")
        return self.data[i, j]

    def mosaic(self) -> np.ndarray:
        """All views tiled: block ``(i, j)`` is view ``(i, j)``; shape (N K, N L)."""
        n, _, kk, ll = self.data.shape
        return self.data.transpose(0, 2, 1, 3).reshape(n * kk, n * ll)

    def epi_horizontal(self, i0: int | None = None, k0: int | None = None) -> np.ndarray:
        """Horizontal EPIs ``E[j, l] = L[i0, j, k0, l]``.

        ``i0`` defaults to the central angular row; with ``k0`` None returns all
        lenslet rows at once, shape (K, N, L); else shape (N, L).
        """
        i0 = self.n_angular // 2 if i0 is None else i0
        self._check_angle(i0, "i0")
        e = self.data[i0].transpose(1, 0, 2)  # (K, N_j, L)
        if k0 is None:
            return e
        if not 0 <= k0 < e.shape[0]:
            raise InputError(f"k0 = {k0} is outside the {e.shape[0]} lenslet rows")
        return e[k0]

    def epi_vertical(self, j0: int | None = None, l0: int | None = None) -> np.ndarray:
        """Vertical EPIs ``E[i, k] = L[i, j0, k, l0]``.

        ``j0`` defaults to the central angular column; with ``l0`` None returns
        all lenslet columns at once, shape (L, N, K); else shape (N, K).
        """
        j0 = self.n_angular // 2 if j0 is None else j0
        self._check_angle(j0, "j0")
        e = self.data[:, j0].transpose(2, 0, 1)  # (L, N_i, K)
        if l0 is None:
            return e
        if not 0 <= l0 < e.shape[0]:
            raise InputError(f"l0 = {l0} is outside the {e.shape[0]} lenslet columns")
        return e[l0]

    def rectified_image(self) -> np.ndarray:
        """The rectified raw image: pixel ``(k N + i, l N + j) = L[i, j, k, l]``."""
        n, _, kk, ll = self.data.shape
        return self.data.transpose(2, 0, 3, 1).reshape(kk * n, ll * n)

    @staticmethod
    def from_rectified_image(
        image: np.ndarray,
        n_angular: int,
        optics: Microscope,
        grid: LensletGrid,
        first_lenslet: tuple[int, int],
        mask: np.ndarray | None = None,
    ) -> LightField:
        """Inverse of :meth:`rectified_image`."""
        image = np.asarray(image)
        n = int(n_angular)
        if image.ndim != 2 or image.shape[0] % n or image.shape[1] % n:
            raise InputError(
                f"a rectified image of shape {image.shape} is not made of {n} x {n} blocks"
            )
        kk, ll = image.shape[0] // n, image.shape[1] // n
        data = image.reshape(kk, n, ll, n).transpose(1, 3, 0, 2)
        m = np.ones((kk, ll), bool) if mask is None else np.asarray(mask, bool)
        return LightField(
            np.ascontiguousarray(data, dtype=np.float32), m, optics, grid, first_lenslet
        )

    def _check_angle(self, v: int, name: str) -> None:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise InputError(f"{name} = {v!r} must be an integer")
        if not 0 <= v < self.n_angular:
            raise InputError(f"{name} = {v} is outside the {self.n_angular} angular samples")


def rectify(
    raw: np.ndarray,
    optics: Microscope,
    grid: LensletGrid,
    *,
    n_angular: int | None = None,
    order: int = 1,
) -> LightField:
    """Resample a raw frame so that every lenslet covers ``N x N`` pixels.

    Parameters
    ----------
    raw : ndarray, shape (rows, cols)
        Camera frame (photons or counts with the offset removed).
    optics : Microscope
    grid : LensletGrid
        The lenslet grid on this sensor (from :func:`lfmloc.decode.calibrate.calibrate_grid`).
    n_angular : int, optional
        Odd pixels per lenslet after rectification; default the odd integer
        nearest the grid's pitch (19 for the paper).
    order : int
        Interpolation order (0 to 5; 1 bilinear).

    Returns
    -------
    LightField
        Over the lenslets whose index box holds every whole lenslet; partial
        ones are masked.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise InputError(f"raw has shape {raw.shape}; expected a 2-D frame (rows, cols)")
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise InputError(f"raw has dtype {raw.dtype}; expected integer or real pixels")
    if not np.all(np.isfinite(raw)):
        raise InputError("raw contains NaN or infinite pixels")
    if tuple(raw.shape) != tuple(optics.sensor_shape_px):
        raise InputError(
            f"the frame is {raw.shape[0]} x {raw.shape[1]} px but the optics' sensor is "
            f"{optics.sensor_shape_px[0]} x {optics.sensor_shape_px[1]}; pass "
            "optics.replace(sensor_shape_px=frame.shape) (positions are relative to its centre)"
        )
    for name, v in (("order", order), ("n_angular", n_angular)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Integral)):
            raise InputError(f"{name} = {v!r} must be an integer")
    if not 0 <= order <= 5:
        raise InputError(f"order = {order} must be an interpolation order from 0 to 5")
    pitch = float(np.mean(grid.pitch_px))
    if n_angular is None:
        n_angular = int(2 * round((pitch - 1) / 2) + 1)
    if n_angular < 3 or n_angular % 2 == 0:
        raise InputError(f"n_angular = {n_angular} must be an odd integer >= 3")
    kr, lr = grid.lenslet_range(raw.shape, whole=True)
    if len(kr) < 2 or len(lr) < 2:
        raise InputError(
            f"a {raw.shape} frame holds fewer than 2 x 2 whole lenslets of this grid; "
            "check the grid against the image"
        )
    n = n_angular
    frac = (np.arange(n) - (n - 1) / 2.0) / n
    kk = np.arange(kr.start, kr.stop)[:, None] + frac[None, :]  # (K, N)
    ll = np.arange(lr.start, lr.stop)[:, None] + frac[None, :]  # (L, N)
    shape4 = (len(kr), n, len(lr), n)
    kg = np.broadcast_to(kk[:, :, None, None], shape4)
    lg = np.broadcast_to(ll[None, None, :, :], shape4)
    rows, cols = grid.lenslet_to_sensor(kg, lg)
    vals = map_coordinates(
        raw.astype(np.float64), [rows.ravel(), cols.ravel()], order=order, mode="nearest"
    ).reshape(len(kr), n, len(lr), n)
    vals *= grid.pitch_px[0] * grid.pitch_px[1] / n**2  # photons per rectified pixel
    # mask: lenslets whose four corners are on the sensor
    kc, lc = np.meshgrid(np.arange(kr.start, kr.stop), np.arange(lr.start, lr.stop), indexing="ij")
    mask = np.ones(kc.shape, bool)
    for dk in (-0.5, 0.5):
        for dl in (-0.5, 0.5):
            r, c = grid.lenslet_to_sensor(kc + dk, lc + dl)
            mask &= (
                (r >= -0.5) & (r <= raw.shape[0] - 0.5) & (c >= -0.5) & (c <= raw.shape[1] - 0.5)
            )
    data = np.ascontiguousarray(vals.transpose(1, 3, 0, 2), dtype=np.float32)
    data[:, :, ~mask] = 0.0
    return LightField(data, mask, optics, grid, (kr.start, lr.start))


def to_sensor(
    image: np.ndarray, lf: LightField, shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Resample a rectified image (the layout of :meth:`LightField.rectified_image`, photons
    per rectified pixel) back onto the camera's pixels: the inverse map of :func:`rectify`.

    Each camera pixel takes the bilinear interpolation of the rectified image at its
    lenslet coordinates, scaled to photons per camera pixel; pixels outside the light
    field's whole lenslets are zero.

    Parameters
    ----------
    image : ndarray, shape (K N, L N)
        On ``lf``'s lenslets (``lf.first_lenslet`` is its first lenslet).
    lf : LightField
        Gives the grid, the lenslets and ``N``.
    shape : (int, int), optional
        The sensor (default the optics' ``sensor_shape_px``).

    Returns
    -------
    ndarray, float32, shape ``shape``
        Photons per camera pixel.
    """
    n = lf.n_angular
    kk, ll = lf.mask.shape
    image = np.asarray(image, dtype=np.float64)
    if image.shape != (kk * n, ll * n):
        raise InputError(
            f"a rectified image of {image.shape} does not match the light field's "
            f"{kk * n} x {ll * n}"
        )
    rows, cols = lf.optics.sensor_shape_px if shape is None else shape
    masked = image * np.repeat(np.repeat(lf.mask, n, axis=0), n, axis=1)
    out = np.zeros((rows, cols), dtype=np.float32)
    c = np.arange(cols, dtype=float)
    scale = n**2 / (lf.grid.pitch_px[0] * lf.grid.pitch_px[1])
    for r0 in range(0, rows, 256):
        r = np.arange(r0, min(r0 + 256, rows), dtype=float)
        rr, cc = np.meshgrid(r, c, indexing="ij")
        k, l = lf.grid.sensor_to_lenslet(rr, cc)
        fr = (k - lf.first_lenslet[0]) * n + (n - 1) / 2.0
        fc = (l - lf.first_lenslet[1]) * n + (n - 1) / 2.0
        vals = map_coordinates(masked, [fr, fc], order=1, mode="constant", cval=0.0)
        out[r0 : r0 + len(r)] = vals * scale
    return out
