"""Pattern stacks: point patterns over depths and a lattice of sub-lenslet offsets.

:class:`PatternStack` holds them; :func:`lattice_offsets_um` places the
offsets inside a lenslet. For a rotationally symmetric pupil only the
patterns not related by the square lenslet's mirror and diagonal symmetries
are stored (:func:`unique_offset_pairs`) and the others are views of them;
with other aberrations every offset is stored (:func:`stored_offset_pairs`).
The stacks are built by :mod:`lfmloc.forward.build` (points) and
:mod:`lfmloc.forward.balls` (balls).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..optics import Microscope
from .pupil import pupil_is_radial
from .sampling import Sampling

__all__ = ["PatternStack", "lattice_offsets_um", "unique_offset_pairs", "stored_offset_pairs"]


def lattice_offsets_um(optics: Microscope, n_offsets: int) -> np.ndarray:
    """Sub-lenslet source offsets (um at the specimen), ``n_offsets`` evenly inside a lenslet.

    Symmetric about the lenslet centre: ``(a - (n - 1) / 2) p / n`` for
    ``a = 0 .. n - 1`` (for 5: -2, -1, 0, 1, 2 um with the paper's optics).
    """
    if n_offsets < 1:
        raise InputError(f"n_offsets = {n_offsets} must be >= 1")
    p = optics.lenslet_pitch_specimen_um
    return (np.arange(n_offsets) - (n_offsets - 1) / 2.0) * p / n_offsets


@dataclass(eq=False)
class PatternStack:
    """Patterns of point sources over depths and sub-lenslet offsets.

    ``pattern(m, a, b)`` is the pattern of a source at depth ``depths_um[m]``,
    ``y = offsets_um[a]``, ``x = offsets_um[b]`` from the centre of the middle
    lenslet of its window (``2 radius_lenslets[m] + 1`` lenslets square).
    For a rotationally symmetric pupil only the patterns not related by the
    square lenslet's mirror and diagonal symmetries are stored
    (:func:`unique_offset_pairs`); the others are views (flips, transposes).
    With other aberrations (Zernike ``m != 0``) those symmetries do not hold
    and every offset is stored, ``unique[m][a * n + b]``
    (:func:`stored_offset_pairs`); the layout is told by the number stored.

    Raises
    ------
    InputError
        When the optics' pupil is not rotationally symmetric but only the
        symmetric offsets are stored (views of them would be wrong).
    """

    optics: Microscope
    sampling: Sampling
    level: str
    depths_um: np.ndarray
    offsets_um: np.ndarray
    radius_lenslets: np.ndarray
    unique: list[np.ndarray]  # per depth: (n_unique, H, W) float32

    def __post_init__(self) -> None:
        n = len(self.offsets_um)
        if n > 1 and not pupil_is_radial(self.optics):
            if any(len(u) != n * n for u in self.unique):
                raise InputError(
                    "this pattern stack stores only the mirror-symmetric sub-lenslet offsets, "
                    "but the optics' aberrations are not rotationally symmetric; compute every "
                    "offset (forward.stored_offset_pairs)"
                )

    @property
    def samples_per_lenslet(self) -> int:
        return self.sampling.pixels_per_lenslet * (
            1 if self.level == "pixel" else self.sampling.oversampling
        )

    def pattern(self, m: int, a: int, b: int) -> np.ndarray:
        """Pattern for depth index ``m``, row-offset index ``a``, column-offset index ``b``."""
        n = len(self.offsets_um)
        if not (0 <= m < len(self.unique) and 0 <= a < n and 0 <= b < n):
            raise InputError(
                f"pattern index (m={m}, a={a}, b={b}) out of range: {len(self.unique)} depths, "
                f"{n} offsets"
            )
        if n > 1 and len(self.unique[m]) == n * n:  # every offset stored
            return self.unique[m][a * n + b]
        c = (n - 1) / 2.0
        ua, ub = abs(a - c), abs(b - c)
        swap = ua > ub
        if swap:
            ua, ub = ub, ua
        idx = _unique_index(n)[(ua, ub)]
        arr = self.unique[m][idx]
        if swap:
            arr = arr.T
        if a < c:
            arr = arr[::-1, :]
        if b < c:
            arr = arr[:, ::-1]
        return arr

    def depth_index(self, z_um: float) -> int:
        m = int(np.argmin(np.abs(self.depths_um - z_um)))
        if abs(self.depths_um[m] - z_um) > 1e-6:
            raise InputError(f"depth {z_um} um is not in this pattern stack")
        return m

    @property
    def nbytes(self) -> int:
        return int(sum(u.nbytes for u in self.unique))


def unique_offset_pairs(n: int) -> list[tuple[float, float]]:
    """Offset index pairs ``(|a - c|, |b - c|)`` with ``|a - c| <= |b - c|`` (``c = (n - 1) / 2``):
    the patterns not related by the square lenslet's mirror and diagonal symmetries."""
    c = (n - 1) / 2.0
    vals = sorted({abs(a - c) for a in range(n)})
    return [(u, v) for i, u in enumerate(vals) for v in vals[i:]]


def stored_offset_pairs(optics: Microscope, n: int) -> list[tuple[float, float]]:
    """The offset pairs ``(a - c, b - c)`` (row, column, in offset steps from the lenslet
    centre) whose patterns a :class:`PatternStack` of these optics stores, in order.

    :func:`unique_offset_pairs` for a rotationally symmetric pupil; every pair
    (``a`` major) when an aberration breaks the square lenslet's symmetries.
    """
    if pupil_is_radial(optics):
        return unique_offset_pairs(n)
    c = (n - 1) / 2.0
    return [(a - c, b - c) for a in range(n) for b in range(n)]


@functools.lru_cache(maxsize=16)
def _unique_index(n: int) -> dict[tuple[float, float], int]:
    return {p: i for i, p in enumerate(unique_offset_pairs(n))}
