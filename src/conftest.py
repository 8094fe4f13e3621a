"""Doctest collection of ``src``: the napari widgets need magicgui (``lfmloc[napari]``)."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("magicgui") else ["lfmloc/napari/_widgets.py"]
