name: lfmloc
display_name: lfmloc
visibility: public
contributions:
  commands:
    - id: lfmloc.get_reader
      python_name: lfmloc.napari._reader:get_reader
      title: Open light-field frames (TIFF, OME-Zarr) and lfmloc tables
    - id: lfmloc.make_sample
      python_name: lfmloc.napari._sample:make_sample
      title: A simulated light-field frame of three cells, with its truth
    - id: lfmloc.calibrate_widget
      python_name: lfmloc.napari._widgets:CalibrateWidget
      title: Calibrate the lenslet grid
    - id: lfmloc.localize_widget
      python_name: lfmloc.napari._widgets:LocalizeWidget
      title: Localize the cells
    - id: lfmloc.traces_widget
      python_name: lfmloc.napari._widgets:TracesWidget
      title: Traces of the selected cells
  readers:
    - command: lfmloc.get_reader
      filename_patterns: ["*.tif", "*.tiff", "*.TIF", "*.TIFF", "*.csv", "*.zarr"]
      accepts_directories: true
  sample_data:
    - key: three_cells
      display_name: Light field, three cells (simulated)
      command: lfmloc.make_sample
  widgets:
    - command: lfmloc.calibrate_widget
      display_name: Calibrate
    - command: lfmloc.localize_widget
      display_name: Localize
    - command: lfmloc.traces_widget
      display_name: Traces
