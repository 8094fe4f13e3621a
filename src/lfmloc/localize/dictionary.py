"""Depth-aware EPI dictionaries (method.md section 4).

An atom is the epipolar image (EPI) of one source at the centre of a lenslet
and at one depth: the light field ``L[i, j, k, l]`` of the source on its own
lenslet row ``k``, summed over the angular rows ``i``, as a function of the
angular column ``j`` (the channel) and the lenslet column ``l`` (the
convolution axis). Lateral position is handled by shifting the atom along
``l`` (convolution), so only depth needs atoms. The same atoms serve the
vertical EPIs (``j`` and ``l`` swapped for ``i`` and ``k``): a source at a
lenslet centre is symmetric under that transpose for square lenslets.

Kinds of atoms:

``"ball"``
    A uniform ball of radius ``r*`` (the paper's, default 5 um), from the
    ball stacks of :mod:`lfmloc.forward.balls` (wave-optics patterns).
``"point"``
    The wave-optics pattern of a point source.
``"ray"``
    Straight sheared lines: the ray of each angular sample crosses the native
    object plane ``z tan(theta_j)`` from the source (the phase-space-style
    baseline), one lenslet wide.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import cache as _cache
from .. import forward
from ..errors import InputError
from ..forward.balls import BALL_MODULES
from ..forward.build import PATTERN_MODULES
from ..optics import Microscope

__all__ = ["Dictionary", "build_dictionary", "ray_shift_lenslets", "KINDS"]

KINDS = ("ball", "point", "ray")
_DICT_VERSION = 1


def ray_shift_lenslets(optics: Microscope, n_angular: int, z_um: float) -> np.ndarray:
    """Lenslet shift of each angular sample's ray at depth ``z_um`` (ray atoms).

    Angular pixel ``j`` samples the pupil at ``rho = (j - c) / R`` with ``R``
    the pupil's radius in rectified pixels; its ray leaves the source at
    ``sin(theta) = rho NA / n`` and crosses the native object plane
    ``z tan(theta)`` away, i.e. ``z tan(theta) / p`` lenslets. Samples outside
    the pupil get NaN.
    """
    c = (n_angular - 1) / 2.0
    radius_px = optics.micro_image_fill * n_angular / 2.0
    rho = (np.arange(n_angular) - c) / radius_px
    s = rho * optics.numerical_aperture / optics.medium_index
    out = np.full(n_angular, np.nan)
    inside = np.abs(rho) <= 1.0
    t = s[inside] / np.sqrt(1.0 - s[inside] ** 2)
    out[inside] = z_um * t / optics.lenslet_pitch_specimen_um
    return out


@dataclass(frozen=True, eq=False)
class Dictionary:
    """EPI atoms over depth.

    Attributes
    ----------
    atoms : ndarray, float32, shape (M, N, W)
        ``atoms[m, j, w]``: channel ``j`` (angular sample), lenslet
        ``w - W // 2`` from the source's lenslet; unit L2 norm.
    depths_um : ndarray, shape (M,)
    norms : ndarray, shape (M,)
        L2 norm of each atom before normalisation, for a source emitting one
        detected photon (``0`` marks a unit-less kind, ``ray``): a coefficient
        ``c`` is ``c / norms[m]`` detected photons.
    kind : str
    radius_um : float
    optics : Microscope
    """

    atoms: np.ndarray
    depths_um: np.ndarray
    norms: np.ndarray
    kind: str
    radius_um: float
    optics: Microscope

    def __post_init__(self) -> None:
        a = self.atoms
        if a.ndim != 3 or a.shape[2] % 2 == 0:
            raise InputError(f"atoms have shape {a.shape}; expected (M, N, W) with W odd")
        if len(self.depths_um) != a.shape[0] or len(self.norms) != a.shape[0]:
            raise InputError("a dictionary needs one depth and one norm per atom")
        if self.kind not in KINDS:
            raise InputError(f"kind = {self.kind!r} must be one of {', '.join(KINDS)}")

    @property
    def centre(self) -> int:
        """Index along ``W`` of the source's lenslet."""
        return self.atoms.shape[2] // 2

    @property
    def n_atoms(self) -> int:
        return int(self.atoms.shape[0])

    @property
    def depth_step_um(self) -> float:
        d = self.depths_um
        return float(d[1] - d[0]) if len(d) > 1 else 0.0

    def check_depths(self, low_um: float, high_um: float) -> None:
        """Refuse a requested depth range the atoms do not cover."""
        d0, d1 = float(self.depths_um[0]), float(self.depths_um[-1])
        if low_um < d0 - 1e-9 or high_um > d1 + 1e-9:
            raise InputError(
                f"depth range [{low_um:g}, {high_um:g}] um is outside the dictionary's "
                f"[{d0:g}, {d1:g}] um; build a dictionary with --depths covering it"
            )

    def save(self, path: str | os.PathLike) -> None:
        """Write an ``.npz`` file (atoms, depths, norms, kind, radius, optics TOML)."""
        np.savez(
            path,
            atoms=self.atoms,
            depths_um=self.depths_um,
            norms=self.norms,
            kind=np.array(self.kind),
            radius_um=np.array(self.radius_um),
            optics=np.array(self.optics.to_toml()),
            version=np.array(_DICT_VERSION),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dictionary:
        """Read a file written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as f:
                optics = Microscope.from_toml_string(str(f["optics"]))
                return cls(
                    f["atoms"].astype(np.float32),
                    f["depths_um"].astype(float),
                    f["norms"].astype(float),
                    str(f["kind"]),
                    float(f["radius_um"]),
                    optics,
                )
        except FileNotFoundError:
            raise InputError(f"{path}: no such dictionary file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(
                f"{path}: not an lfmloc dictionary ({type(exc).__name__}); "
                "make one with `lfmloc dictionary`"
            ) from None


def _half_width(optics: Microscope, depths: np.ndarray, radius_um: float) -> int:
    dist = np.abs(np.asarray(depths) - optics.native_plane_offset_um) + radius_um
    reach = float(np.max(forward.footprint_radius_lenslets(optics, dist)))
    return int(math.ceil(reach + radius_um / optics.lenslet_pitch_specimen_um + 0.5)) + 1


def _cache_key(optics: Microscope, payload: dict) -> str:
    payload = dict(payload)
    payload.update(
        {
            "version": _DICT_VERSION,
            "code": _cache.source_digest(*PATTERN_MODULES, *BALL_MODULES, "localize/dictionary.py"),
            "optics": forward.optics_key(optics),
        }
    )
    return _cache.entry_key(payload)


def build_dictionary(
    optics: Microscope,
    depths_um: np.ndarray | None = None,
    *,
    kind: str = "ball",
    radius_um: float = 5.0,
    half_width_lenslets: int | None = None,
    n_offsets: int = 5,
    sampling: forward.Sampling | None = None,
    stack: forward.PatternStack | None = None,
    cache: bool = True,
    progress: bool = False,
) -> Dictionary:
    """Atoms for every depth in ``depths_um``.

    Parameters
    ----------
    optics : Microscope
    depths_um : array of shape (M,), optional
        Evenly spaced depths (um); default -60 to 60 um in 1 um steps.
    kind : {"ball", "point", "ray"}
    radius_um : float
        Ball radius ``r*`` (um); ignored by the other kinds.
    half_width_lenslets : int, optional
        Atoms span ``2 h + 1`` lenslets; default the largest footprint plus
        the ball plus one lenslet.
    n_offsets : int
        Source lattice of the ball (offsets per lenslet; :func:`lfmloc.forward.ball_weights`).
    sampling : forward.Sampling, optional
    stack : forward.PatternStack, optional
        The :func:`lfmloc.forward.source_stack` to take the atoms from (its depths must be
        ``depths_um``, with an odd ``n_offsets``); default computed (and
        cached) here.
    cache : bool
        Read and write the on-disk caches (patterns and atoms).
    progress : bool

    Returns
    -------
    Dictionary

    Examples
    --------
    >>> import numpy as np
    >>> from lfmloc.optics import Microscope
    >>> from lfmloc.localize.dictionary import build_dictionary
    >>> d = build_dictionary(Microscope.preset("song2020"), np.arange(-20.0, 21.0, 10.0),
    ...                      kind="ray")
    >>> d.atoms.shape                  # 5 depths, 19 angular samples, 15 lenslets
    (5, 19, 15)
    >>> bool(np.allclose(np.linalg.norm(d.atoms.reshape(5, -1), axis=1), 1.0))
    True
    """
    if kind not in KINDS:
        raise InputError(f"kind = {kind!r} must be one of {', '.join(KINDS)}")
    depths = np.arange(-60.0, 61.0, 1.0) if depths_um is None else np.asarray(depths_um, float)
    forward.check_lattice_depths(depths)
    if not (np.isfinite(radius_um) and radius_um >= 0):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if kind == "ball" and radius_um == 0:
        raise InputError("a ball dictionary needs radius_um > 0 (use kind='point' for points)")
    r = radius_um if kind == "ball" else 0.0
    h = _half_width(optics, depths, r) if half_width_lenslets is None else int(half_width_lenslets)
    if h < 1:
        raise InputError(f"half_width_lenslets = {h} must be >= 1")
    nw = 2 * h + 1
    if sampling is None:
        sampling = forward.choose_sampling(optics)
    n = sampling.pixels_per_lenslet
    key = _cache_key(
        optics,
        {
            "kind": kind,
            "radius_um": r,
            "depths": [round(float(z), 6) for z in depths],
            "h": h,
            "n_offsets": n_offsets,
            "sampling": sampling.to_dict(),
        },
    )
    path = _cache.cache_dir() / "dictionary" / f"{key}.npz"
    if cache and stack is None and path.exists():
        try:
            d = Dictionary.load(path)
            if d.atoms.shape == (len(depths), n, nw) and d.kind == kind:
                return d
        except InputError:
            pass  # recompute
    atoms = np.zeros((len(depths), n, nw))
    norms = np.zeros(len(depths))
    if kind == "ray":
        for m, z in enumerate(depths):
            shift = ray_shift_lenslets(optics, n, float(z))
            for j in np.nonzero(np.isfinite(shift))[0]:
                pos = h + shift[j]
                i0 = math.floor(pos)
                f = pos - i0
                for idx, wt in ((i0, 1.0 - f), (i0 + 1, f)):
                    if 0 <= idx < nw:
                        atoms[m, j, idx] += wt
            norms[m] = 0.0
    else:
        if stack is None:
            stack = forward.source_stack(
                optics, depths, r, n_offsets, sampling=sampling, cache=cache, progress=progress
            )
        eff = optics.collection_efficiency
        c = (n_offsets - 1) // 2
        for m in range(len(depths)):
            pat = stack.pattern(m, c, c)
            rm = int(stack.radius_lenslets[m])
            lf = forward.image_to_lightfield(pat, n)  # (N, N, 2 rm + 1, 2 rm + 1), source at rm
            row = lf[:, :, rm, :].sum(axis=0)  # (N, 2 rm + 1)
            lo, hi = max(rm - h, 0), min(rm + h + 1, 2 * rm + 1)
            atoms[m, :, lo - (rm - h) : hi - (rm - h)] = row[:, lo:hi] / eff
    nrm = np.linalg.norm(atoms.reshape(len(depths), -1), axis=1)
    if np.any(nrm == 0):
        raise InputError("an atom is empty; widen half_width_lenslets")
    if kind != "ray":
        norms = nrm
    d = Dictionary((atoms / nrm[:, None, None]).astype(np.float32), depths, norms, kind, r, optics)
    if cache:
        _save_cached(d, path)
    return d


def _save_cached(d: Dictionary, path: Path) -> None:
    _cache.write_atomically(path, d.save)
