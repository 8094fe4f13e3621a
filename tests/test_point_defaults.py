"""Kind-dependent defaults: beads (points) get a wider depth range, the acceptance of a crowded
bead field and detection rounds until a round adds little; cells keep theirs. Fits that end on
the depth range's edge are counted, so that a run can say the range is too narrow."""

import dataclasses

import numpy as np
import pytest

from lfmloc.cli import build_parser
from lfmloc.cli import localize as localize_cli
from lfmloc.errors import InputError
from lfmloc.localize.accept import accept, count_at_depth_edge
from lfmloc.localize.fit import CellFit
from lfmloc.localize.settings import (
    CELL_DEFAULTS,
    POINT_DEFAULTS,
    ROUND_MIN_GAIN_REL,
    Settings,
    round_adds_enough,
    settings_from_options,
)


def _values(s: Settings) -> dict:
    return {k: getattr(s, k) for k in POINT_DEFAULTS}


def test_points_and_cells_resolve_their_own_defaults():
    assert _values(Settings()) == CELL_DEFAULTS
    assert _values(Settings(kind="point", radius_um=0.0)) == POINT_DEFAULTS
    assert _values(Settings(kind="ray", radius_um=0.0)) == POINT_DEFAULTS  # points, ray atoms
    assert _values(settings_from_options(kind="point")) == POINT_DEFAULTS
    # what a bead field needs differs from the cells' in every one of them
    assert all(POINT_DEFAULTS[k] != CELL_DEFAULTS[k] for k in POINT_DEFAULTS)
    assert POINT_DEFAULTS["depth_max_um"] > CELL_DEFAULTS["depth_max_um"]
    assert POINT_DEFAULTS["min_explained"] < CELL_DEFAULTS["min_explained"]


def test_given_values_win_over_the_kind_defaults():
    s = settings_from_options(
        kind="point", depths_um=(-30.0, 30.0, 1.0), detect_rounds=2, min_explained=0.7
    )
    assert (s.depth_min_um, s.depth_max_um, s.detect_rounds, s.min_explained) == (
        -30.0,
        30.0,
        2,
        0.7,
    )
    assert s.min_blob_delta == POINT_DEFAULTS["min_blob_delta"]
    cells = Settings(min_blob_delta=0.0, detect_rounds=3)
    assert cells.min_blob_delta == 0.0 and cells.detect_rounds == 3
    # a resolved setting stays what it resolved to when another field changes
    assert dataclasses.replace(Settings(), merge_um=3.0).min_explained == 0.75
    for bad in (dict(detect_rounds="many"), dict(min_explained="auto-ish")):
        with pytest.raises(InputError, match="'auto'") as exc:
            Settings(**bad)
        assert "\n" not in str(exc.value)


def test_command_line_points_take_the_point_defaults():
    parser = build_parser()
    flags = parser.parse_args(["localize", "RAW.tif", "--out", "c.csv", "--kind", "point"])
    assert _values(localize_cli.settings_from(flags)) == POINT_DEFAULTS
    flags = parser.parse_args(["localize", "RAW.tif", "--out", "c.csv"])
    assert _values(localize_cli.settings_from(flags)) == CELL_DEFAULTS
    flags = parser.parse_args(
        ["localize", "RAW.tif", "--out", "c.csv", "--kind", "point", "--min-blob-delta", "5"]
    )
    assert localize_cli.settings_from(flags).min_blob_delta == 5.0


def test_rounds_continue_while_a_round_adds_enough():
    assert not round_adds_enough(10, 10) and not round_adds_enough(10, 9)
    assert round_adds_enough(0, 1) and round_adds_enough(10, 11)  # one more of a few
    n = 400
    least = int(np.ceil(ROUND_MIN_GAIN_REL * n))
    assert round_adds_enough(n, n + least) and not round_adds_enough(n, n + least - 1)
    # monotone in what the round added
    ok = [round_adds_enough(n, n + g) for g in range(0, 3 * least)]
    assert ok == sorted(ok)


def _fit(z_um, snr=100.0, brightness=1e4):
    return CellFit(
        x_lenslet_um=0.0,
        y_lenslet_um=10.0 * z_um,  # apart: none is merged into another
        z_um=z_um,
        brightness=brightness,
        brightness_sig=100.0,
        x_sig_um=0.1,
        y_sig_um=0.1,
        z_sig_um=0.2,
        snr=snr,
        explained=0.95,
        radius_um=0.0,
        box=(0, 1, 0, 1),
        model=np.zeros((1, 1)),
    )


def test_fits_on_the_depth_edge_are_counted_not_reported():
    st = settings_from_options(kind="point", depths_um=(-40.0, 40.0, 1.0), min_snr=25.0)
    fits = [
        _fit(-40.0),  # on the lower edge
        _fit(39.9),  # within a quarter step of the upper edge
        _fit(39.5),  # inside
        _fit(0.0),
        _fit(40.0, snr=10.0),  # on the edge but not significant
        _fit(-40.0, brightness=-5.0),  # negative
    ]
    assert count_at_depth_edge(fits, st) == 2
    kept = accept(fits, st)
    assert sorted(f.z_um for f in kept) == [0.0, 39.5]
    assert count_at_depth_edge(kept, st) == 0
