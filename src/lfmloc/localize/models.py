"""What localization needs per instrument, built once: the dictionary and the fit's models.

:func:`prepare` builds (or loads from the on-disk cache) the depth dictionary
of EPI atoms and the *source stacks* of the continuous fit (balls of radius
``r*``, of ``small_radius_um``, and of the radii a fitted radius is
interpolated between, centred on a lattice of sub-lenslet offsets and
depths) for one microscope and one set of
:class:`~lfmloc.localize.settings.Settings`. Every frame of a recording then
reuses them: ``models = prepare(optics, settings)`` once, then
``localize(frame, models, grid, camera)`` per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from .. import forward
from .._checks import require_type
from ..cache import cache_dir
from ..errors import InputError
from ..optics import Microscope
from . import dictionary as dic_mod
from .settings import MODEL_FIELDS, Settings

__all__ = ["Models", "prepare"]


@dataclass(frozen=True, eq=False)
class Models:
    """The dictionary and the fit's source stacks for one instrument and settings.

    Attributes
    ----------
    optics : Microscope
        The instrument they were built for (the sensor shape does not matter).
    settings : Settings
        The settings they were built for; :meth:`check` refuses others that
        change :data:`~lfmloc.localize.settings.MODEL_FIELDS`.
    dictionary : Dictionary
        EPI atoms over the settings' depths.
    stack : PatternStack
        Light fields of the fit's model (a ball of ``radius_um``; a point for
        0) on the source lattice (:func:`~lfmloc.forward.source_stack`).
        The ball atoms are taken from it.
    small_stack : PatternStack or None
        The same for balls of ``small_radius_um`` (None when that is None).
    radius_stacks : tuple of (float, PatternStack)
        The ball stacks a fitted radius is interpolated between
        (:attr:`~lfmloc.localize.settings.Settings.radius_nodes_um`, increasing;
        ``stack`` and ``small_stack`` among them where their radii are nodes);
        empty when the radius is not fitted.
    seconds : float
        Time it took to build or load them.
    """

    optics: Microscope
    settings: Settings
    dictionary: dic_mod.Dictionary
    stack: forward.PatternStack
    small_stack: forward.PatternStack | None
    seconds: float
    radius_stacks: tuple[tuple[float, forward.PatternStack], ...] = ()

    def check(self, optics: Microscope | None = None, settings: Settings | None = None) -> None:
        """Refuse optics or settings these models were not built for (one-line InputError)."""
        if optics is not None:
            diff = [f for f in forward.PSF_FIELDS if getattr(optics, f) != getattr(self.optics, f)]
            if diff:
                raise InputError(
                    f"the models were prepared for other optics ({', '.join(diff)} differ); "
                    "call prepare() with these optics"
                )
        if settings is not None:
            self.dictionary.check_depths(settings.depth_min_um, settings.depth_max_um)
            diff = [f for f in MODEL_FIELDS if getattr(settings, f) != getattr(self.settings, f)]
            if diff:
                raise InputError(
                    f"the models were prepared for other settings ({', '.join(diff)} differ); "
                    "call prepare() with these settings"
                )

    def summary(self) -> dict:
        """For sidecars: the dictionary's kind, radius, depths and shape."""
        d = self.dictionary
        return {
            "kind": d.kind,
            "radius_um": d.radius_um,
            "depths_um": [float(d.depths_um[0]), float(d.depths_um[-1]), d.depth_step_um],
            "atoms": list(d.atoms.shape),
            "fit_radius_um": self.settings.fit_radius_um,
            "small_radius_um": self.settings.small_radius_um,
            "radius_nodes_um": [r for r, _ in self.radius_stacks],
        }

    def stack_for(self, radius_um: float) -> forward.PatternStack | None:
        """The source stack of exactly this radius, if one was built."""
        r = float(radius_um)
        if abs(r - self.settings.fit_radius_um) < 1e-9:
            return self.stack
        if self.small_stack is not None and abs(r - float(self.settings.small_radius_um)) < 1e-9:
            return self.small_stack
        for node, st in self.radius_stacks:
            if abs(r - node) < 1e-9:
                return st
        return None


def _checked_dictionary(
    dic: dic_mod.Dictionary, optics: Microscope, settings: Settings
) -> dic_mod.Dictionary:
    """A user's dictionary: the same optics, covering the depths; its atoms in that range."""
    diff = [f for f in forward.PSF_FIELDS if getattr(dic.optics, f) != getattr(optics, f)]
    if diff:
        raise InputError(
            f"the dictionary was built for other optics ({', '.join(diff)} differ); "
            "build one for this microscope with `lfmloc dictionary`"
        )
    dic.check_depths(settings.depth_min_um, settings.depth_max_um)
    keep = (dic.depths_um >= settings.depth_min_um - 1e-9) & (
        dic.depths_um <= settings.depth_max_um + 1e-9
    )
    return dic_mod.Dictionary(
        dic.atoms[keep], dic.depths_um[keep], dic.norms[keep], dic.kind, dic.radius_um, dic.optics
    )


def prepare(
    optics: Microscope,
    settings: Settings | None = None,
    *,
    dictionary: dic_mod.Dictionary | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> Models:
    """Build (or load from the on-disk cache) the dictionary and the fit's source stacks.

    Parameters
    ----------
    optics : Microscope
    settings : Settings, optional
        Default :class:`Settings`.
    dictionary : Dictionary, optional
        Use this one (from :func:`~lfmloc.localize.dictionary.build_dictionary`
        or ``lfmloc dictionary``) instead of building one; it must be for the
        same optics and cover the settings' depths (atoms outside them are
        dropped).
    progress : bool
        Progress bars for what is computed (cached parts load in seconds).
    log : callable, optional
        Called with one line announcing a one-time computation (depths not in
        the cache yet), e.g. ``print``.

    Returns
    -------
    Models

    Examples
    --------
    >>> from lfmloc import Microscope
    >>> from lfmloc.localize import Settings, prepare
    >>> models = prepare(Microscope.preset("song2020"),
    ...                  Settings(kind="ray", depth_min_um=-10, depth_max_um=10,
    ...                           depth_step_um=5, refine=False))
    >>> models.dictionary.atoms.shape
    (5, 19, 9)
    """
    require_type(
        optics,
        Microscope,
        "optics",
        "give Microscope.preset('song2020') or Microscope.from_toml(path)",
    )
    if settings is not None:
        require_type(
            settings,
            Settings,
            "settings",
            "give a Settings (Settings(**options) for a dict of options) or None",
        )
    if dictionary is not None:
        require_type(
            dictionary,
            dic_mod.Dictionary,
            "dictionary",
            "give one from build_dictionary() or Dictionary.load(path), or None",
        )
    settings = Settings() if settings is None else settings
    depths = settings.depths_um
    r_fit = settings.fit_radius_um
    radii = [r_fit] + ([] if settings.small_radius_um is None else [settings.small_radius_um])
    radii += [r for r in settings.radius_nodes_um if r not in radii]
    if dictionary is None and settings.kind == "point" and r_fit != 0:
        radii.append(0.0)  # point atoms beside a ball fit
    t = time.perf_counter()
    missing = {r: forward.missing_depths(optics, depths, r) for r in radii}
    todo = max(missing.values())
    if log is not None and todo:
        log(
            f"one-time build for this instrument: wave-optics models at {todo} of "
            f"{len(depths)} depths ({depths[0]:g}..{depths[-1]:g} um), cached in "
            f"{cache_dir()} for later runs"
        )
    points = None  # the point patterns every stack to build needs, computed (or loaded) once
    balls = [r for r, n in missing.items() if n and r > 0]
    if balls:
        need = forward.stack_depths(depths, max(balls), 1.0)
        points = forward.PatternComputer(optics).stack(need, 5, level="pixel", progress=progress)

    def source(r: float) -> forward.PatternStack:
        return forward.source_stack(optics, depths, r, points=points, progress=progress)

    stack = source(r_fit)
    if dictionary is not None:
        dic = _checked_dictionary(dictionary, optics, settings)
    else:
        shared = settings.kind == "ball" or (settings.kind == "point" and r_fit == 0)
        dic = dic_mod.build_dictionary(
            optics,
            depths,
            kind=settings.kind,
            radius_um=settings.radius_um,
            stack=stack if shared else None,
            progress=progress,
        )
    small = None
    if settings.small_radius_um is not None:
        small = source(settings.small_radius_um)
    built = {r_fit: stack} | ({} if small is None else {float(settings.small_radius_um): small})
    nodes = []
    for r in settings.radius_nodes_um:
        st = next((s for rr, s in built.items() if abs(rr - r) < 1e-9), None)
        if st is None:
            st = source(r)
        nodes.append((float(r), st))
    return Models(
        optics, replace(settings), dic, stack, small, time.perf_counter() - t, tuple(nodes)
    )
