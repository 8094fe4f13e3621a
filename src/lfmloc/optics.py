"""The instrument: a frozen, validated description of a light-field microscope.

A :class:`Microscope` holds the parameters a microscopist reads off the
components (objective, tube lens, microlens array, camera) and derives every
quantity the rest of lfmloc needs (aperture angle, lenslet pitch at the
specimen, pixels per lenslet, angular sampling, depth of field, ...).

Units are in the names: ``_um`` micrometres, ``_mm`` millimetres, ``_rad``
radians, ``_deg`` degrees, ``_px`` sensor pixels. Magnifications and indices
are dimensionless.

The built-in preset ``song2020`` is the instrument of Song et al. 2020
(supplement, section B)::

    >>> from lfmloc.optics import Microscope
    >>> scope = Microscope.preset("song2020")
    >>> round(scope.pixels_per_lenslet, 2)
    19.23
    >>> round(scope.lenslet_pitch_specimen_um, 2)
    5.0
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import OpticsError

__all__ = [
    "Microscope",
    "PRESETS",
    "PINNABLE",
    "levoy_depth_of_field_um",
    "sparrow_limit_um",
    "FNumberMismatchWarning",
    "UnusualOpticsWarning",
    "FIELD_RANGES",
    "FieldRange",
]

PRESETS = ("song2020",)

#: The largest sensor (pixels) lfmloc handles; larger frames are refused before reading.
MAX_SENSOR_PX = 16384 * 16384

#: Lenslet shapes the wave-optics model accepts.
LENSLET_SHAPES = ("square",)

#: The largest Zernike coefficient accepted (radians RMS).
MAX_ZERNIKE_RAD = 20.0
#: The highest Noll index accepted (radial order 20).
MAX_NOLL_INDEX = 231
#: The largest native-plane offset accepted (um).
MAX_NATIVE_PLANE_OFFSET_UM = 1000.0
#: Default uncertainty of an instrument's depth origin (um) and depth scale (relative) when
#: its optics are nominal: see :attr:`Microscope.depth_offset_sig_um`.
DEPTH_OFFSET_SIG_UM = 0.2
DEPTH_SCALE_SIG_REL = 0.015
#: The parameters a description may pin against :func:`lfmloc.decode.effective.effective_optics`
#: (the two that set the micro-images' fill), in the order that function prefers to change them.
PINNABLE = ("lenslet_focal_length_um", "numerical_aperture")
#: Fields that old TOML files may lack, with the value they then take.
OPTIONAL_FIELDS = {
    "pinned": (),
    "zernike_rad": (),
    "native_plane_offset_um": 0.0,
    "depth_offset_sig_um": DEPTH_OFFSET_SIG_UM,
    "depth_scale_sig_rel": DEPTH_SCALE_SIG_REL,
}


class FNumberMismatchWarning(UserWarning):
    """The lenslets' f-number does not match the objective's image-side f-number."""


def sparrow_limit_um(wavelength_um: float, na: float, magnification: float) -> float:
    """Sparrow resolution limit at the native image plane, ``0.47 lambda M / NA`` (um).

    Supplement eq. (20). Multiply by ``1 / magnification`` for the specimen side.
    """
    return 0.47 * wavelength_um * magnification / na


def levoy_depth_of_field_um(
    n_angular: float, wavelength_um: float, na: float, index: float
) -> float:
    """Depth of field of a light-field microscope, ``(2 + N^2) lambda n / (2 NA^2)`` (um).

    Levoy et al. 2006, as used in the supplement (section C.5) with
    ``N`` the number of resolvable angular samples per lenslet. The supplement
    evaluates it with ``index = 1`` (87.64 um for the paper's optics at
    0.65 um); the physical value for a water-immersion objective uses
    ``index = 1.33``.
    """
    return (2.0 + n_angular**2) * wavelength_um * index / (2.0 * na**2)


class FieldRange(NamedTuple):
    """What one optics field may be: a hard range (outside it the instrument cannot exist
    or lfmloc cannot model it: refused), the reason, and a usual range (outside it: a
    warning on loading, :class:`UnusualOpticsWarning`)."""

    low: float
    high: float
    low_inclusive: bool
    why: str
    usual_low: float
    usual_high: float


#: The numeric fields' ranges (their units in their names).
FIELD_RANGES = {
    "magnification": FieldRange(0.0, 1000.0, False, "an objective magnification", 2.0, 150.0),
    "numerical_aperture": FieldRange(
        0.0,
        1.7,
        False,
        "NA = n sin(alpha) is below the immersion index, at most 1.7 for the "
        "densest immersion media",
        0.05,
        1.5,
    ),
    "medium_index": FieldRange(
        1.0,
        2.0,
        True,
        "no medium has an index below vacuum's 1; immersion media stay below 2",
        1.0,
        1.6,
    ),
    "wavelength_um": FieldRange(
        0.3,
        2.0,
        True,
        "a fluorescence emission wavelength, near-UV to near-IR, in micrometres",
        0.38,
        1.0,
    ),
    "tube_focal_length_mm": FieldRange(
        0.0, 5000.0, False, "a tube-lens focal length in millimetres", 50.0, 500.0
    ),
    "lenslet_pitch_um": FieldRange(
        1.0,
        10000.0,
        True,
        "a microlens must be larger than the wavelength to focus it",
        20.0,
        2000.0,
    ),
    "lenslet_focal_length_um": FieldRange(
        0.0, 1e6, False, "a microlens focal length in micrometres", 100.0, 1e5
    ),
    "pixel_size_um": FieldRange(
        0.2, 1000.0, True, "a camera pixel pitch in micrometres", 1.0, 50.0
    ),
    "relay_magnification": FieldRange(0.01, 100.0, True, "a relay magnification", 0.1, 10.0),
}

#: The fastest lens possible in air: f-number 0.5 (image-side NA 1).
MIN_F_NUMBER = 0.5
#: Lenslet f-numbers outside this range are unusual (a warning on loading).
USUAL_LENSLET_F_NUMBER = (2.0, 100.0)


class UnusualOpticsWarning(UserWarning):
    """An optics value that is possible but far from any instrument lfmloc was made for."""


@dataclass(frozen=True)
class Microscope:
    """A light-field microscope: objective, tube lens, microlens array, camera.

    Parameters
    ----------
    magnification : float
        Objective magnification with its design tube lens (25 for the paper).
    numerical_aperture : float
        Objective NA; must be below ``medium_index``.
    medium_index : float
        Refractive index of the immersion medium and specimen (1.33 water).
    wavelength_um : float
        Emission wavelength in vacuum, micrometres (0.52 for GCaMP/GFP).
    tube_focal_length_mm : float
        Tube-lens focal length, millimetres (180).
    lenslet_pitch_um : float
        Microlens pitch at the native image plane, micrometres (125).
    lenslet_focal_length_um : float
        Microlens focal length, micrometres (1250, i.e. f/10).
    lenslet_shape : str
        ``"square"`` (100 % fill factor, the paper's array). Circular lenslets
        are not modelled yet.
    pixel_size_um : float
        Camera pixel pitch, micrometres (6.5).
    sensor_shape_px : tuple of int
        Camera (rows, cols) in pixels ((2048, 2048)).
    relay_magnification : float
        Magnification of the relay between the lenslets' back focal plane and
        the camera (1 when the camera sits at that plane).
    zernike_rad : tuple of (int, float) pairs
        Optical aberrations as a pupil phase ``W(rho, phi) = sum c_j Z_j(rho, phi)``
        (radians), given as ``(noll_index, c_j)`` pairs; default ``()``, ideal
        optics. ``Z_j`` is the Noll-normalised Zernike polynomial (unit RMS over
        the unit disc), so ``c_j`` is the term's RMS phase in radians (times
        ``lambda0 / (2 pi)`` for the RMS wavefront error). The pupil coordinates
        are ``rho = sin(theta) / sin(alpha)`` (theta the ray's angle to the axis
        in the medium, alpha the aperture half-angle) and ``phi`` the ray's
        azimuth in the sensor frame of :mod:`lfmloc` (the frame the patterns
        and reported positions use: from the +x axis, sensor columns, towards
        +y, sensor rows). Noll 1 (piston) is accepted and has no effect; 2, 3
        (tilts) shift the pattern; 4 is defocus; 5, 6 astigmatism; 7, 8 coma;
        11 primary spherical aberration (e.g. from an index mismatch). A
        positive defocus coefficient ``c_4`` acts like moving the source
        towards the objective by ``4 sqrt(3) c_4 n / (k0 NA^2)`` (paraxially).
        Stored sorted by Noll index. Rotationally symmetric terms (m = 0:
        Noll 1, 4, 11, 22, 37, ...) keep the fast radial model; any other term
        makes every pattern a 2-D pupil computation (pattern stacks then keep
        every sub-lenslet offset: 2-3 x the time per depth, 4 x the memory). TOML:
        ``zernike_rad = [[5, 0.3], [11, 0.5]]``.
    native_plane_offset_um : float
        Where the instrument's true native object plane lies relative to the
        nominal one (um, > 0 deeper, default 0). A source at reported depth
        ``z`` is modelled ``z - native_plane_offset_um`` from the true native
        plane: a bead at the true native plane (where its light falls into its
        own lenslet's micro-image, the sharp image of the pupil) is reported at
        ``z = native_plane_offset_um``. Reported depths keep the nominal origin.
    depth_offset_sig_um, depth_scale_sig_rel : float
        How well this description fixes the instrument's depth origin (um) and
        depth scale (relative): an error shared by every cell of a frame, which
        no fit to the frame can see (its lenslets agree with each other), added
        to each cell's ``z_sig_um`` as
        ``sqrt(z_sig_fit**2 + depth_offset_sig_um**2 + (depth_scale_sig_rel * dz)**2)``
        with ``dz = z - native_plane_offset_um``. Defaults 0.2 um and 0.015: the
        shared depth errors of frames from models other than the fit's, nominal
        optics (benchmarks/bench_mismatch.py: pyolaf's independent model of the
        same optics reads depths 1-2.2 % apart; 0.5 rad rms of spherical
        aberration shifts them by 0.3 um). A wrong lenslet focal length on a
        real instrument is a larger scale error (10 % in f_ML: about 7 % in
        depth); fit it with ``lfmloc fit-psf``, or state what is known here.
        Set both to 0 for the fit's own (statistical) standard errors alone.
        The depth patterns do not depend on them.
    pinned : tuple of str
        Parameters of :data:`PINNABLE` known to be right, which the white image's fill
        must not change (:func:`lfmloc.decode.effective.effective_optics`); default
        ``()``: the lenslet focal length is the one adjusted. TOML:
        ``pinned = ["lenslet_focal_length_um"]`` (then the NA is adjusted). The patterns
        do not depend on it (it is no part of the model cache's key).

    Raises
    ------
    OpticsError
        For impossible optics: a numeric field outside its range of
        :data:`FIELD_RANGES` (the message names the field, its value, the range
        and why), NA not below the medium index, lenslets faster than f/0.5 or an
        image-side NA above 1, a wavelength that looks like nanometres, an unknown lenslet
        shape, a sensor shape that is not two positive integers, Zernike terms
        that are not ``(integer Noll index 1..231, finite coefficient)`` pairs,
        repeat a Noll index or exceed 20 rad, or a native-plane offset that is
        not finite or beyond 1000 um.

    Notes
    -----
    TOML files without ``zernike_rad`` and ``native_plane_offset_um`` (written
    before these fields existed) load as ideal optics with no offset.
    """

    magnification: float = 25.0
    numerical_aperture: float = 1.0
    medium_index: float = 1.33
    wavelength_um: float = 0.52
    tube_focal_length_mm: float = 180.0
    lenslet_pitch_um: float = 125.0
    lenslet_focal_length_um: float = 1250.0
    lenslet_shape: str = "square"
    pixel_size_um: float = 6.5
    sensor_shape_px: tuple[int, int] = field(default=(2048, 2048))
    relay_magnification: float = 1.0
    zernike_rad: tuple[tuple[int, float], ...] = ()
    native_plane_offset_um: float = 0.0
    depth_offset_sig_um: float = DEPTH_OFFSET_SIG_UM
    depth_scale_sig_rel: float = DEPTH_SCALE_SIG_REL
    pinned: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name, r in FIELD_RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise OpticsError(f"{name} must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise OpticsError(f"{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
            if name == "wavelength_um" and value >= 100.0 * r.low:
                raise OpticsError(
                    f"wavelength_um = {value:g} looks like nanometres; give the wavelength "
                    f"in micrometres (accepted range {r.low:g} to {r.high:g}, e.g. 0.52)"
                )
            above_low = value >= r.low if r.low_inclusive else value > r.low
            if not (above_low and value <= r.high):
                bracket = "[" if r.low_inclusive else "("
                raise OpticsError(
                    f"{name} = {value:g} is out of range; it must be in "
                    f"{bracket}{r.low:g}, {r.high:g}] ({r.why})"
                )
        if self.numerical_aperture >= self.medium_index:
            raise OpticsError(
                f"numerical_aperture = {self.numerical_aperture:g} is not below "
                f"medium_index = {self.medium_index:g}; NA must be < n (0 < NA < n)"
            )
        if self.lenslet_f_number < MIN_F_NUMBER:
            raise OpticsError(
                f"lenslet_focal_length_um = {self.lenslet_focal_length_um:g} makes the "
                f"{self.lenslet_pitch_um:g} um lenslets f/{self.lenslet_f_number:.3g}; it must be "
                f">= {MIN_F_NUMBER * self.lenslet_pitch_um:g} um (f/{MIN_F_NUMBER:g}: no lens in "
                "air is faster)"
            )
        if self.objective_image_f_number < MIN_F_NUMBER:
            raise OpticsError(
                f"magnification = {self.magnification:g} with numerical_aperture = "
                f"{self.numerical_aperture:g} gives an image-side NA of {self.image_side_na:.3g}; "
                "it must be <= 1 (magnification >= numerical_aperture: the image is in air)"
            )
        if self.lenslet_shape not in LENSLET_SHAPES:
            raise OpticsError(
                f"lenslet_shape = {self.lenslet_shape!r} is not modelled; accepted: "
                + ", ".join(repr(s) for s in LENSLET_SHAPES)
            )
        shape = self.sensor_shape_px
        try:
            shape = tuple(int(s) for s in shape)
            ok = len(shape) == 2 and all(
                s > 0 and float(s) == float(t)
                for s, t in zip(shape, self.sensor_shape_px, strict=True)
            )
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise OpticsError(
                f"sensor_shape_px = {self.sensor_shape_px!r} must be two positive integers "
                "(rows, cols)"
            )
        if shape[0] * shape[1] > MAX_SENSOR_PX:
            raise OpticsError(
                f"sensor_shape_px = {shape} is larger than lfmloc handles "
                f"({MAX_SENSOR_PX // 1_000_000} Mpx, e.g. 16384 x 16384)"
            )
        object.__setattr__(self, "sensor_shape_px", shape)
        if self.pixels_per_lenslet < 3:
            raise OpticsError(
                f"only {self.pixels_per_lenslet:.2f} pixels per lenslet "
                "(lenslet_pitch_um * relay_magnification / pixel_size_um); at least 3 are needed"
            )
        object.__setattr__(self, "zernike_rad", _check_zernike(self.zernike_rad))
        off = self.native_plane_offset_um
        if isinstance(off, bool) or not isinstance(off, numbers.Real) or not math.isfinite(off):
            raise OpticsError(
                f"native_plane_offset_um must be a finite number of micrometres, got {off!r}"
            )
        if abs(off) > MAX_NATIVE_PLANE_OFFSET_UM:
            raise OpticsError(
                f"native_plane_offset_um = {off:g} um is out of range; it must be within "
                f"+-{MAX_NATIVE_PLANE_OFFSET_UM:g} um"
            )
        object.__setattr__(self, "native_plane_offset_um", float(off))
        for name, hi in (
            ("depth_offset_sig_um", MAX_NATIVE_PLANE_OFFSET_UM),
            ("depth_scale_sig_rel", 1.0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 <= v <= hi:
                raise OpticsError(f"{name} must be a number from 0 to {hi:g}, got {v!r}")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "pinned", _check_pinned(self.pinned))

    def depth_sigma_um(self, z_um: np.ndarray, z_sig_fit_um: np.ndarray) -> np.ndarray:
        """A depth's standard error with the instrument's shared depth error added (um).

        ``sqrt(z_sig_fit_um**2 + depth_offset_sig_um**2 + (depth_scale_sig_rel * dz)**2)``,
        ``dz = z_um - native_plane_offset_um`` (see :attr:`depth_offset_sig_um`).

        Examples
        --------
        >>> m = Microscope.preset().replace(depth_offset_sig_um=0.3, depth_scale_sig_rel=0.02)
        >>> m.depth_sigma_um(np.array([0.0, 20.0]), np.array([0.4, 0.0])).round(3).tolist()
        [0.5, 0.5]
        """
        dz = np.asarray(z_um, float) - self.native_plane_offset_um
        return np.sqrt(
            np.asarray(z_sig_fit_um, float) ** 2
            + self.depth_offset_sig_um**2
            + (self.depth_scale_sig_rel * dz) ** 2
        )

    # ------------------------------------------------------------------ presets, I/O
    @classmethod
    def preset(cls, name: str = "song2020") -> Microscope:
        """Return a built-in instrument by name (``"song2020"``)."""
        if name not in PRESETS:
            raise OpticsError(f"unknown preset {name!r}; available: {', '.join(PRESETS)}")
        text = resources.files("lfmloc").joinpath("presets", f"{name}.toml").read_text()
        return cls.from_toml_string(text, source=f"preset {name}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "input") -> Microscope:
        """Build from a mapping with the field names as keys.

        Values that are possible but unusual (:meth:`unusual_values`) give an
        :class:`UnusualOpticsWarning` each. Every field is required except those of
        :data:`OPTIONAL_FIELDS`
        (``zernike_rad``, ``native_plane_offset_um``, ``depth_offset_sig_um``,
        ``depth_scale_sig_rel``), which files written
        before they existed lack; they then take their defaults.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise OpticsError(
                f"{source}: unknown key(s) {', '.join(unknown)}; accepted keys: {', '.join(names)}"
            )
        missing = [n for n in names if n not in values and n not in OPTIONAL_FIELDS]
        if missing:
            raise OpticsError(f"{source}: missing key(s) {', '.join(missing)}")
        kwargs = dict(values)
        if isinstance(kwargs["sensor_shape_px"], list):
            kwargs["sensor_shape_px"] = tuple(kwargs["sensor_shape_px"])
        scope = cls(**kwargs)
        for line in scope.unusual_values():
            warnings.warn(f"{source}: {line}", UnusualOpticsWarning, stacklevel=2)
        return scope

    @classmethod
    def from_toml_string(cls, text: str, source: str = "TOML") -> Microscope:
        """Parse the TOML written by :meth:`to_toml` (a ``[microscope]`` table)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise OpticsError(f"{source}: not valid TOML ({exc})") from None
        if set(data) != {"microscope"} or not isinstance(data["microscope"], dict):
            raise OpticsError(f"{source}: expected a single [microscope] table")
        return cls.from_dict(data["microscope"], source=source)

    @classmethod
    def from_toml(cls, path: str | Path) -> Microscope:
        """Read a microscope description from a TOML file."""
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise OpticsError(f"optics file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise OpticsError(f"cannot read optics file {path}: {exc}") from None
        return cls.from_toml_string(text, source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (the TOML keys; lists, not tuples)."""
        d = dataclasses.asdict(self)
        d["sensor_shape_px"] = list(self.sensor_shape_px)
        d["zernike_rad"] = [[j, c] for j, c in self.zernike_rad]
        d["pinned"] = list(self.pinned)
        return d

    def to_toml(self) -> str:
        """Serialise as TOML text; :meth:`from_toml_string` reads it back exactly."""
        lines = ["[microscope]"]
        for key, value in self.to_dict().items():
            if isinstance(value, str):
                lines.append(f'{key} = "{value}"')
            elif key == "zernike_rad":
                terms = ", ".join(f"[{int(j)}, {float(c)!r}]" for j, c in value)
                lines.append(f"{key} = [{terms}]")
            elif key == "pinned":
                names = ", ".join(f'"{v}"' for v in value)
                lines.append(f"{key} = [{names}]")
            elif isinstance(value, list):
                lines.append(f"{key} = [{', '.join(str(int(v)) for v in value)}]")
            else:
                lines.append(f"{key} = {float(value)!r}")
        return "\n".join(lines) + "\n"

    def replace(self, **changes: Any) -> Microscope:
        """A copy with some parameters changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ derived numbers
    @property
    def objective_focal_length_mm(self) -> float:
        """Objective focal length ``f_tl / M`` (7.2 mm for the paper)."""
        return self.tube_focal_length_mm / self.magnification

    @property
    def aperture_half_angle_rad(self) -> float:
        """Half-angle of the collected cone in the medium, ``asin(NA / n)``."""
        return math.asin(self.numerical_aperture / self.medium_index)

    @property
    def image_side_na(self) -> float:
        """NA of the cone converging on the native image plane, ``NA / M``."""
        return self.numerical_aperture / self.magnification

    @property
    def collection_efficiency(self) -> float:
        """Fraction of an isotropic emitter's photons inside the objective's cone.

        ``(1 - cos alpha) / 2``; the wave-optics patterns of :mod:`lfmloc.forward`
        sum to this number for a source whose light falls on the sensor.
        """
        return (1.0 - math.cos(self.aperture_half_angle_rad)) / 2.0

    @property
    def lenslet_pitch_specimen_um(self) -> float:
        """Lenslet pitch referred to the specimen, ``d / M`` (5 um)."""
        return self.lenslet_pitch_um / self.magnification

    @property
    def total_magnification(self) -> float:
        """Specimen-to-camera magnification (objective times relay)."""
        return self.magnification * self.relay_magnification

    @property
    def pixel_size_specimen_um(self) -> float:
        """Camera pixel referred to the specimen (um)."""
        return self.pixel_size_um / self.total_magnification

    @property
    def pixels_per_lenslet(self) -> float:
        """Camera pixels per lenslet pitch, ``d * relay / pixel`` (19.23; not an integer)."""
        return self.lenslet_pitch_um * self.relay_magnification / self.pixel_size_um

    @property
    def rectified_pixels_per_lenslet(self) -> int:
        """The odd integer nearest :attr:`pixels_per_lenslet` (19), used after rectification."""
        n = self.pixels_per_lenslet
        lo = int(math.floor(n))
        lo = lo if lo % 2 == 1 else lo - 1
        return lo if n - lo <= lo + 2 - n else lo + 2

    def sparrow_limit_um(self, wavelength_um: float | None = None) -> float:
        """Sparrow limit at the native image plane (um); 7.64 um at 0.65 um."""
        wl = self.wavelength_um if wavelength_um is None else wavelength_um
        return sparrow_limit_um(wl, self.numerical_aperture, self.magnification)

    def angular_samples_per_lenslet(self, wavelength_um: float | None = None) -> float:
        """Resolvable angular samples across a lenslet, ``d / R_sparrow`` (16.37 at 0.65 um)."""
        return self.lenslet_pitch_um / self.sparrow_limit_um(wavelength_um)

    def depth_of_field_um(
        self, wavelength_um: float | None = None, index: float | None = None
    ) -> float:
        """Depth of field ``(2 + N^2) lambda n / (2 NA^2)`` (um).

        ``index`` defaults to the medium index; the supplement uses 1.
        """
        wl = self.wavelength_um if wavelength_um is None else wavelength_um
        n = self.medium_index if index is None else index
        return levoy_depth_of_field_um(
            self.angular_samples_per_lenslet(wl), wl, self.numerical_aperture, n
        )

    @property
    def sensor_size_um(self) -> tuple[float, float]:
        """Camera (height, width) in micrometres."""
        r, c = self.sensor_shape_px
        return (r * self.pixel_size_um, c * self.pixel_size_um)

    @property
    def field_of_view_um(self) -> tuple[float, float]:
        """Field of view at the specimen, (height, width) in um (532.48 for the paper)."""
        h, w = self.sensor_size_um
        return (h / self.total_magnification, w / self.total_magnification)

    @property
    def lenslets_across(self) -> tuple[int, int]:
        """Whole lenslets across the sensor, (rows, cols) (106 x 106)."""
        h, w = self.sensor_size_um
        p = self.lenslet_pitch_um * self.relay_magnification
        return (int(math.floor(h / p + 1e-9)), int(math.floor(w / p + 1e-9)))

    @property
    def angular_range_rad(self) -> float:
        """Angular range recorded behind one lenslet, ``2 atan(d / (2 f_ML))`` (0.0999 rad).

        The supplement quotes the paraxial ``d / f_ML = 0.1 rad = 5.73 deg``.
        """
        return 2.0 * math.atan(self.lenslet_pitch_um / (2.0 * self.lenslet_focal_length_um))

    @property
    def angular_step_rad(self) -> float:
        """Image-side ray angle per camera pixel behind a lenslet, ``pixel / (relay f_ML)``.

        0.2979 deg for the paper's optics; the supplement divides the paraxial
        0.1 rad by 19.2 px (0.2984 deg) and prints 0.2986 deg.
        """
        return self.pixel_size_um / (self.relay_magnification * self.lenslet_focal_length_um)

    @property
    def lenslet_f_number(self) -> float:
        """Microlens f-number ``f_ML / d`` (10)."""
        return self.lenslet_focal_length_um / self.lenslet_pitch_um

    @property
    def objective_image_f_number(self) -> float:
        """Image-side f-number of the objective, ``M / (2 NA)`` (12.5)."""
        return 1.0 / (2.0 * self.image_side_na)

    @property
    def micro_image_fill(self) -> float:
        """Diameter of the pupil's image behind a lenslet over the lenslet pitch.

        ``lenslet_f_number / objective_image_f_number``; 1 when the
        f-numbers match (micro-images tile the sensor), above 1 when
        neighbouring micro-images overlap (0.8 for the paper).
        """
        return self.lenslet_f_number / self.objective_image_f_number

    def check_f_number(self, low: float = 0.75, high: float = 1.05) -> bool:
        """Warn (:class:`FNumberMismatchWarning`) when the f-numbers do not match.

        Returns True when :attr:`micro_image_fill` lies in ``[low, high]``.
        Above ``high`` neighbouring micro-images overlap (angular aliasing);
        below ``low`` most of each micro-image is dark and pixels are wasted.
        """
        fill = self.micro_image_fill
        if fill > high:
            warnings.warn(
                f"lenslet f-number f/{self.lenslet_f_number:.3g} is slower than the objective's "
                f"image-side f/{self.objective_image_f_number:.3g}: micro-images overlap "
                f"(fill {fill:.2f}); use lenslets of f-number <= "
                f"{self.objective_image_f_number:.3g}",
                FNumberMismatchWarning,
                stacklevel=2,
            )
            return False
        if fill < low:
            warnings.warn(
                f"lenslet f-number f/{self.lenslet_f_number:.3g} is much faster than the "
                f"objective's image-side f/{self.objective_image_f_number:.3g}: each "
                f"micro-image fills only {fill:.0%} of its lenslet",
                FNumberMismatchWarning,
                stacklevel=2,
            )
            return False
        return True

    def unusual_values(self) -> list[str]:
        """One line for each value that is possible but outside its usual range
        (:data:`FIELD_RANGES`, :data:`USUAL_LENSLET_F_NUMBER`); empty for common optics.

        Examples
        --------
        >>> Microscope.preset().unusual_values()
        []
        >>> Microscope.preset().replace(wavelength_um=1.5).unusual_values()[0][:40]
        'wavelength_um = 1.5 is unusual (usually '
        """
        lines = []
        for name, r in FIELD_RANGES.items():
            v = getattr(self, name)
            if not r.usual_low <= v <= r.usual_high:
                lines.append(
                    f"{name} = {v:g} is unusual (usually {r.usual_low:g} to {r.usual_high:g}, "
                    f"{r.why}); check the value and its unit"
                )
        lo, hi = USUAL_LENSLET_F_NUMBER
        if not lo <= self.lenslet_f_number <= hi:
            lines.append(
                f"the lenslets are f/{self.lenslet_f_number:.3g} (lenslet_focal_length_um / "
                f"lenslet_pitch_um), unusual (usually f/{lo:g} to f/{hi:g}); check both values"
            )
        return lines

    def derived_table(self, wavelength_um: float | None = None) -> list[tuple[str, str, str]]:
        """(quantity, value, unit) rows of the derived numbers, for printing."""
        wl = (
            self.wavelength_um
            if wavelength_um is None
            else self.replace(wavelength_um=wavelength_um).wavelength_um
        )  # validated like the constructor
        fov = self.field_of_view_um
        sensor = self.sensor_size_um
        nl = self.lenslets_across
        rows = [
            ("wavelength", f"{wl:.4g}", "um"),
            ("objective focal length", f"{self.objective_focal_length_mm:.4g}", "mm"),
            ("aperture half-angle", f"{math.degrees(self.aperture_half_angle_rad):.2f}", "deg"),
            ("image-side NA", f"{self.image_side_na:.4g}", ""),
            ("collection efficiency (1 - cos a) / 2", f"{self.collection_efficiency:.4f}", ""),
            ("lenslet pitch at specimen", f"{self.lenslet_pitch_specimen_um:.4g}", "um"),
            ("pixel at specimen", f"{self.pixel_size_specimen_um:.4g}", "um"),
            ("pixels per lenslet", f"{self.pixels_per_lenslet:.4f}", "px"),
            ("rectified pixels per lenslet", f"{self.rectified_pixels_per_lenslet}", "px"),
            ("Sparrow limit (image side)", f"{self.sparrow_limit_um(wl):.3f}", "um"),
            ("angular samples per lenslet", f"{self.angular_samples_per_lenslet(wl):.2f}", ""),
            (
                "depth of field (n = 1, as the paper)",
                f"{self.depth_of_field_um(wl, 1.0):.2f}",
                "um",
            ),
            ("depth of field (n = medium)", f"{self.depth_of_field_um(wl):.2f}", "um"),
            ("sensor size", f"{sensor[0] / 1000:.3f} x {sensor[1] / 1000:.3f}", "mm"),
            ("field of view at specimen", f"{fov[0]:.2f} x {fov[1]:.2f}", "um"),
            ("lenslets across sensor", f"{nl[0]} x {nl[1]}", ""),
            ("angular range per lenslet", f"{self.angular_range_rad:.4f}", "rad"),
            ("angular step per pixel", f"{math.degrees(self.angular_step_rad):.4f}", "deg"),
            ("lenslet f-number", f"{self.lenslet_f_number:.3g}", ""),
            ("objective image-side f-number", f"{self.objective_image_f_number:.3g}", ""),
            ("micro-image fill", f"{self.micro_image_fill:.2f}", ""),
        ]
        if self.zernike_rad:
            terms = ", ".join(f"Z{j} {c:g}" for j, c in self.zernike_rad)
            rows.append(("pupil aberrations (Noll, RMS phase)", terms, "rad"))
        if self.native_plane_offset_um:
            rows.append(("true native plane (nominal z)", f"{self.native_plane_offset_um:g}", "um"))
        return rows


def _check_pinned(names: Any) -> tuple[str, ...]:
    """Validate and normalise ``pinned``: names of :data:`PINNABLE`, in its order."""
    if isinstance(names, str):
        names = (names,)
    usage = f'pin some of {", ".join(map(repr, PINNABLE))}, e.g. pinned = ["{PINNABLE[0]}"]'
    try:
        given = tuple(names)
    except TypeError:
        raise OpticsError(f"pinned = {names!r} is not a list of names; {usage}") from None
    bad = [n for n in given if n not in PINNABLE]
    if bad:
        raise OpticsError(
            f"pinned = {list(given)!r}: {', '.join(map(repr, bad))} cannot be pinned (only the "
            f"parameters the white image's fill sets can); {usage}"
        )
    return tuple(n for n in PINNABLE if n in given)


def _check_zernike(terms: Any) -> tuple[tuple[int, float], ...]:
    """Validate and normalise ``zernike_rad``: sorted ``(noll, coefficient)`` tuples."""
    usage = "give a list of [noll_index, coefficient_rad] pairs, e.g. [[11, 0.5], [5, 0.3]]"
    if isinstance(terms, (str, bytes, dict)) or not hasattr(terms, "__iter__"):
        raise OpticsError(f"zernike_rad = {terms!r} is not a list of pairs; {usage}")
    out: dict[int, float] = {}
    for term in terms:
        if isinstance(term, (str, bytes, dict)) or not hasattr(term, "__len__") or len(term) != 2:
            raise OpticsError(f"zernike_rad term {term!r} is not a pair; {usage}")
        j, c = term
        if isinstance(j, bool) or not isinstance(j, numbers.Integral) or not j >= 1:
            raise OpticsError(
                f"zernike_rad term {list(term)!r}: the Noll index must be an integer >= 1; {usage}"
            )
        if j > MAX_NOLL_INDEX:
            raise OpticsError(
                f"zernike_rad term {list(term)!r}: Noll index above {MAX_NOLL_INDEX} "
                "(radial order 20) is not modelled"
            )
        if isinstance(c, bool) or not isinstance(c, numbers.Real) or not math.isfinite(c):
            raise OpticsError(
                f"zernike_rad term {list(term)!r}: the coefficient must be a finite number "
                "(radians RMS)"
            )
        if abs(c) > MAX_ZERNIKE_RAD:
            raise OpticsError(
                f"zernike_rad term {list(term)!r}: |coefficient| above {MAX_ZERNIKE_RAD:g} rad "
                "RMS is beyond what the model samples; check the units (radians, not nm or waves)"
            )
        if int(j) in out:
            raise OpticsError(f"zernike_rad gives Noll index {int(j)} twice; give each term once")
        out[int(j)] = float(c)
    return tuple(sorted(out.items()))
