"""lfmloc in napari (``pip install lfmloc[napari]``): a reader, sample data and dock widgets.

The plugin is declared in ``napari.yaml`` (npe2) beside this file:

* reader (:mod:`._reader`): raw light-field TIFFs (with the lattice of a
  ``grid.json`` beside them, px) and ``cells.csv`` / ``truth.csv`` as 3D Points
  in um (depth as colour, uncertainty as size; a recording's ``frame`` as a
  time axis; with an ``id`` column, the ``traces.csv`` beside it, :mod:`._traces`);
* sample data (:mod:`._sample`): a 256 x 256 px frame of three cells,
  simulated on the fly, with its truth;
* widgets (:mod:`._widgets`): Calibrate (white image -> lattice, residual,
  grid.json), Localize (settings form, run in a thread with progress and
  Stop; the work is :mod:`._run`) and Traces (the selected cells' traces).

Importing this package does not import napari; :mod:`._widgets` needs magicgui
and napari.
"""
