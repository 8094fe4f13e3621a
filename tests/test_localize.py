"""Localization end to end on simulated frames: ground truth recovered, stages switchable,
bad input refused."""

import dataclasses

import numpy as np
import pytest

from lfmloc import localize as lz
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.localize.evaluate import evaluate, match


def _truth(scene):
    return np.column_stack([scene.x_um, scene.y_um, scene.z_um])


def _run(case, raw=None, settings=None, **kw):
    return lz.localize(
        case["sim"].raw if raw is None else raw,
        case["models"],
        case["grid"],
        case["camera"],
        settings=settings,
        **kw,
    )


def test_recovers_every_cell_to_well_below_a_micrometre(small_case):
    res = _run(small_case)
    ev = evaluate(res.positions, _truth(small_case["scene"]))
    assert ev.recall == 1.0 and ev.precision == 1.0, ev.table()
    # the targets are 1.0 um laterally and 1.5 um in depth; on the model the fit
    # uses, with ~5e4 photons per cell, it does far better
    assert ev.rmse_x_um < 0.3 and ev.rmse_y_um < 0.3 and ev.rmse_z_um < 0.5, ev.table()
    # brightness: ballistic detected photons, within 15 % of the truth
    ie, it = match(res.positions, _truth(small_case["scene"]))
    rel = res.brightness[ie] / small_case["scene"].brightness[it]
    assert np.all(np.abs(rel - 1) < 0.15), rel
    # the standard errors are honest on the model the fit shares: every error within 4 sigma,
    # and the sigmas no more than 5x the errors' scale (not inflated to meaninglessness)
    err = res.positions[ie] - _truth(small_case["scene"])[it]
    sig = np.column_stack([res.x_sig_um, res.y_sig_um, res.z_sig_um])[ie]
    assert np.all(sig > 0) and np.all(np.abs(err) < 4 * sig + 0.02), (err, sig)
    assert np.all(sig < 0.5), sig


def test_refinement_beats_positions_on_the_grids(small_case):
    ref = evaluate(_run(small_case).positions, _truth(small_case["scene"]))
    grid_only = dataclasses.replace(small_case["settings"], refine=False, threshold=0.3)
    raw = evaluate(_run(small_case, settings=grid_only).positions, _truth(small_case["scene"]))
    assert raw.tp >= 2
    assert ref.rmse_3d_um < 0.5 * raw.rmse_3d_um, (ref.rmse_3d_um, raw.rmse_3d_um)


def test_stages_can_be_switched_off(small_case):
    truth = _truth(small_case["scene"])
    for change in (dict(epis="horizontal"), dict(purify="svd"), dict(purify="none")):
        st = dataclasses.replace(small_case["settings"], **change)
        res = _run(small_case, settings=st, keep_intermediate=True)
        ev = evaluate(res.positions, truth)
        assert ev.recall == 1.0, (change, ev.table())
        assert (res.coef_v is None) == (change.get("epis") == "horizontal")
    # the paper's configuration (rank-1 SVD, horizontal EPIs, centroids on the grids) runs on
    # the same models; its rank-1 purification may take the cell 3.7 um from focus with the
    # background (it looks alike in every view), and its positions are within ~2 um
    paper = lz.paper_settings(depth_min_um=-20.0, depth_max_um=20.0)
    ev = evaluate(_run(small_case, settings=paper).positions, truth)
    assert ev.tp >= 2 and ev.fp <= 1, ev.table()
    assert ev.rmse_3d_um < 4.0, ev.table()


def test_translating_the_scene_translates_every_estimate(small_case, scope):
    """Moving the whole scene by a known amount (on a rotated grid) moves every estimate by
    the same amount in the sensor frame."""
    from lfmloc.camera import Camera
    from lfmloc.forward.simulate import Scene, simulate

    sc = small_case["scene"]
    dx, dy = 7.3, -4.1
    moved = Scene(sc.x_um + dx, sc.y_um + dy, sc.z_um, sc.radius_um, sc.brightness)
    sim = simulate(small_case["optics"], moved, 7, grid=small_case["grid"], camera=Camera())
    a = _run(small_case).positions
    b = _run(small_case, raw=sim.raw).positions
    ea = evaluate(a, _truth(sc))
    eb = evaluate(b, _truth(moved))
    assert ea.tp == eb.tp == 3
    shift = np.sort(b[:, 0]) - np.sort(a[:, 0])
    assert np.allclose(shift, dx, atol=0.3), shift
    shift = np.sort(b[:, 1]) - np.sort(a[:, 1])
    assert np.allclose(shift, dy, atol=0.3), shift


def test_scattering_background_does_not_make_cells(small_case):
    from lfmloc.camera import Camera
    from lfmloc.forward.simulate import Scattering, simulate

    sim = simulate(
        small_case["optics"],
        small_case["scene"],
        11,
        grid=small_case["grid"],
        camera=Camera(),
        scattering=Scattering(),
    )
    res = _run(small_case, raw=sim.raw)
    ev = evaluate(res.positions, _truth(small_case["scene"]))
    assert ev.recall == 1.0 and ev.precision == 1.0, ev.table()
    assert ev.rmse_3d_um < 1.0, ev.table()


def test_small_cells_are_found_by_the_fitted_radius_or_the_small_ball(small_case):
    """A radius-1 um cell against r* = 5 um: the fitted radius goes to the range's lower
    end (2 um); with the radius held, the small-ball hypothesis finds it; with neither, the
    r* ball alone explains too little of it and it is rejected."""
    from lfmloc.camera import Camera
    from lfmloc.forward.simulate import Scene, simulate

    scene = Scene([3.2], [-5.0], [3.4], [1.0], [5e4])  # a 2 um cell against r* = 5 um
    sim = simulate(small_case["optics"], scene, 3, grid=small_case["grid"], camera=Camera())
    res = _run(small_case, raw=sim.raw)
    ev = evaluate(res.positions, _truth(scene))
    assert ev.tp == 1 and ev.fp == 0, ev.table()
    assert ev.rmse_3d_um < 0.5, ev.table()
    assert res.model_radius_um[0] == pytest.approx(2.0, abs=0.3)
    held = dataclasses.replace(small_case["settings"], radius_range_rel=None)
    models = lz.prepare(small_case["optics"], held)
    res = lz.localize(sim.raw, models, small_case["grid"], small_case["camera"])
    ev = evaluate(res.positions, _truth(scene))
    assert ev.tp == 1 and ev.fp == 0 and ev.rmse_3d_um < 0.5, ev.table()
    assert res.model_radius_um[0] == held.small_radius_um
    only_big = dataclasses.replace(held, small_radius_um=None)
    models = lz.prepare(small_case["optics"], only_big)
    assert len(lz.localize(sim.raw, models, small_case["grid"], small_case["camera"])) == 0


def test_empty_field_is_refused_as_showing_no_micro_images(small_case):
    from lfmloc.camera import Camera
    from lfmloc.forward.simulate import Scene, simulate

    sim = simulate(
        small_case["optics"],
        Scene([], [], [], [], []),
        3,
        grid=small_case["grid"],
        camera=Camera(),
    )
    with pytest.raises(InputError, match="micro-images|pupil|no light"):
        _run(small_case, raw=sim.raw)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda r: np.zeros_like(r), "all zero"),
        (lambda r: np.full_like(r, 500), "uniform"),
        (lambda r: np.full_like(r, 65535), "uniform|saturated"),
        (lambda r: np.where(np.arange(r.size).reshape(r.shape) % 7 == 0, 65535, r), "saturated"),
        (lambda r: np.where(np.arange(r.size).reshape(r.shape) == 5, np.nan, r), "NaN"),
        (lambda r: r[:300], "lenslets"),
        (lambda r: np.stack([r, r]), "2-D"),
        (lambda r: r.astype(float) - 130.0, "below the camera offset"),  # all of them
        (lambda r: -np.abs(r.astype(float)) - 1, "no positive pixels"),
        (
            lambda r: np.random.default_rng(0).poisson(300, r.shape).astype(np.uint16),
            "no micro-images",
        ),
    ],
)
def test_bad_frames_are_refused_in_one_line(small_case, make, match):
    raw = np.asarray(small_case["sim"].raw)
    bad = make(raw.astype(float) if "nan" in match.lower() else raw)
    with pytest.raises(InputError, match=match) as exc:
        _run(small_case, raw=bad)
    assert "\n" not in str(exc.value)


def test_grid_that_does_not_fit_is_refused(small_case):
    g = small_case["grid"]
    half = LensletGrid(g.pitch_px, g.rotation_deg, (g.origin_px[0] + 9.6, g.origin_px[1] + 9.6))
    turned = dataclasses.replace(g, rotation_deg=g.rotation_deg + 4.0)
    for bad in (half, turned):
        with pytest.raises(InputError, match="no micro-images"):
            lz.localize(small_case["sim"].raw, small_case["models"], bad, small_case["camera"])


def test_depth_range_outside_the_dictionary_is_refused(small_case):
    wide = dataclasses.replace(small_case["settings"], depth_max_um=45.0)
    with pytest.raises(InputError, match="outside the dictionary"):
        _run(small_case, settings=wide)


def test_settings_are_validated():
    with pytest.raises(InputError, match="kind"):
        lz.Settings(kind="gauss")
    with pytest.raises(InputError, match="purify"):
        lz.Settings(purify="pca")
    with pytest.raises(InputError, match="min < max"):
        lz.Settings(depth_min_um=10, depth_max_um=-10)
    with pytest.raises(InputError, match="threshold"):
        lz.Settings(threshold=1.5)
    with pytest.raises(InputError, match="small_radius_um"):
        lz.Settings(small_radius_um=6.0)
    with pytest.raises(InputError, match="point"):
        lz.Settings(radius_um=0.0)
    with pytest.raises(InputError, match="depth planes"):
        lz.Settings(depth_min_um=-5000, depth_max_um=5000)
    with pytest.raises(InputError, match="whole number"):
        lz.Settings(depth_min_um=-10, depth_max_um=10, depth_step_um=3)
    with pytest.raises(InputError, match="finite"):
        lz.Settings(lam_rel=float("nan"))


def test_detect_finds_planted_peaks():
    """Two isolated blobs of coefficients give two candidates at their centroids."""
    from lfmloc.localize.detect import detect

    kk, ll, mm = 20, 20, 41
    depths = np.linspace(-20, 20, mm)
    ch = np.zeros((kk, ll, mm))
    cv = np.zeros((kk, ll, mm))
    for k, l, m, b in ((5, 6, 10, 100.0), (14, 12, 30, 60.0)):
        ch[k, l, m] = b
        ch[k, l + 1, m] = b / 2  # centroid at l + 1/3
        cv[k, l, m] = b
        cv[k, l + 1, m] = b / 2
    c = detect(ch, cv, depths, threshold=0.05)
    assert len(c) == 2
    got = np.column_stack([c.row_lenslet, c.col_lenslet, c.z_um])
    assert np.allclose(got[0], [5, 6 + 1 / 3, depths[10]], atol=1e-6)
    assert np.allclose(got[1], [14, 12 + 1 / 3, depths[30]], atol=1e-6)
    assert np.isclose(c.brightness[0], 150.0)  # photons of the first blob


def test_detect_suppresses_weaker_peaks_of_the_same_cell():
    """A weaker maximum within 2 lenslets and 8 um of a stronger one is the same cell; one
    farther away in depth is another."""
    from lfmloc.localize.detect import detect

    depths = np.linspace(-30, 30, 61)
    ch = np.zeros((20, 20, 61))
    ch[8, 8, 30] = 100.0
    ch[8, 10, 34] = 40.0  # 2 lenslets, 4 um away: suppressed
    ch[8, 10, 45] = 40.0  # 2 lenslets, 15 um away: kept
    c = detect(ch, ch, depths, threshold=0.05)
    assert len(c) == 2, np.column_stack([c.row_lenslet, c.col_lenslet, c.z_um])
    z = np.sort(c.z_um)
    assert abs(z[0]) < 2.0 and z[1] == 15.0, z


def _fit(**kw):
    from lfmloc.localize.fit import CellFit

    base = dict(
        x_lenslet_um=0.0,
        y_lenslet_um=0.0,
        z_um=0.0,
        brightness=1e4,
        brightness_sig=100.0,
        x_sig_um=0.1,
        y_sig_um=0.1,
        z_sig_um=0.2,
        snr=100.0,
        explained=0.95,
        radius_um=5.0,
        box=(0, 1, 0, 1),
        model=np.zeros((1, 1)),
    )
    base.update(kw)
    return CellFit(**base)


def test_acceptance_keeps_significant_explained_distinct_fits():
    from lfmloc.localize.accept import accept

    st = lz.Settings()
    fits = [
        _fit(x_lenslet_um=0.0),  # a cell
        _fit(x_lenslet_um=40.0, snr=st.min_snr - 1),  # not significant
        _fit(x_lenslet_um=80.0, explained=st.min_explained - 0.01),  # poorly explained
        _fit(x_lenslet_um=3.0, brightness=5e3),  # converged onto the first cell
        _fit(x_lenslet_um=0.0, z_um=st.merge_um + 1.0, brightness=5e3),  # another cell
        _fit(x_lenslet_um=120.0, brightness=-5.0),  # negative brightness
    ]
    kept = accept(fits, st)
    assert [(f.x_lenslet_um, f.z_um) for f in kept] == [(0.0, 0.0), (0.0, st.merge_um + 1.0)]


def test_models_are_checked_against_the_settings_they_serve(small_case):
    """Models prepared for one ball radius or depth range refuse other settings in one line;
    per-frame settings (purification, threshold) may change freely."""
    for change in (
        dict(radius_um=4.0),
        dict(kind="point"),
        dict(small_radius_um=None),
        dict(depth_min_um=-10.0),
    ):
        st = dataclasses.replace(small_case["settings"], **change)
        with pytest.raises(InputError, match="prepared for other settings") as exc:
            _run(small_case, settings=st)
        assert "\n" not in str(exc.value)
    other = small_case["optics"].replace(numerical_aperture=0.8)
    with pytest.raises(InputError, match="other optics"):
        small_case["models"].check(other)
    ok = dataclasses.replace(small_case["settings"], threshold=0.1, purify="none")
    assert len(_run(small_case, settings=ok)) == 3


def test_keep_intermediate_is_off_by_default(small_case):
    res = _run(small_case)
    assert res.lightfield is None and res.coef_h is None and res.fits is None
    kept = _run(small_case, keep_intermediate=True)
    assert kept.lightfield is not None and len(kept.fits) == len(kept)


def test_the_instruments_depth_error_joins_z_sigma_only(small_case):
    """The shared depth error (origin and scale) widens z_sig_um by exactly its quadrature
    term and changes nothing else: not the positions, not x/y sigma, not the split-aperture
    disagreement (both halves share it)."""
    m = small_case["models"]
    exact = dataclasses.replace(
        m, optics=m.optics.replace(depth_offset_sig_um=0.0, depth_scale_sig_rel=0.0)
    )
    known = dataclasses.replace(
        m, optics=m.optics.replace(depth_offset_sig_um=0.25, depth_scale_sig_rel=0.03)
    )
    raw, grid, cam = small_case["sim"].raw, small_case["grid"], small_case["camera"]
    a = lz.localize(raw, exact, grid, cam, split=True)
    b = lz.localize(raw, known, grid, cam, split=True)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.x_sig_um, b.x_sig_um)
    np.testing.assert_array_equal(a.split_normalised, b.split_normalised)
    np.testing.assert_allclose(b.z_sig_um**2 - a.z_sig_um**2, 0.25**2 + (0.03 * a.z_um) ** 2)


def test_settings_resolve_the_small_ball_from_the_radius():
    # the small ball (2 um) is tried only below r*: a smaller r* or points have none
    assert lz.Settings().small_radius_um == 2.0
    assert lz.Settings(radius_um=1.5).small_radius_um is None
    assert lz.Settings(kind="point", radius_um=0).small_radius_um is None
    assert lz.Settings(radius_um=1.5).radius_nodes_um[1] == 1.5  # the fitted radius still works
    assert lz.Settings(small_radius_um=None).small_radius_um is None
    assert lz.Settings(radius_um=8.0, small_radius_um=3.0).small_radius_um == 3.0
    with pytest.raises(InputError, match="small_radius_um"):  # an explicit one is checked
        lz.Settings(radius_um=1.5, small_radius_um=2.0)
    with pytest.raises(InputError, match="small_radius_um"):
        lz.Settings(small_radius_um="big")
    # the recorded settings are the resolved ones, and build the same Settings again
    s = lz.Settings(radius_um=1.5)
    assert s.to_dict()["small_radius_um"] is None and lz.Settings(**s.to_dict()) == s
    p = lz.settings_from_options(kind="point", depths_um=(-10.0, 10.0, 1.0), min_snr=None)
    assert (p.radius_um, p.small_radius_um, p.radius_nodes_um) == (0.0, None, ())
    assert p.min_snr == lz.Settings().min_snr  # None is "not given"
    with pytest.raises(InputError, match="unknown localization setting"):
        lz.settings_from_options(lam=3.0)


def test_the_command_lines_defaults_are_the_settings_defaults():
    import argparse

    from lfmloc.cli import localize as localize_cli

    parser = argparse.ArgumentParser()
    localize_cli.add(parser.add_subparsers())
    flags = parser.parse_args(["localize", "RAW.tif", "--out", "cells.csv"])
    assert localize_cli.settings_from(flags) == lz.Settings()
    flags = parser.parse_args(["localize", "RAW.tif", "--out", "c.csv", "--kind", "point"])
    assert localize_cli.settings_from(flags) == lz.Settings(kind="point", radius_um=0.0)
    flags = parser.parse_args(
        ["localize", "RAW.tif", "--out", "c.csv", "--radius-um", "1.5", "--fixed-radius"]
    )
    assert localize_cli.settings_from(flags) == lz.Settings(radius_um=1.5, radius_range_rel=None)


def test_model_settings_are_what_the_models_are_built_from(small_case):
    s = small_case["settings"]
    assert set(lz.settings.MODEL_FIELDS) <= {f.name for f in dataclasses.fields(lz.Settings)}
    assert s.model_fields() == dataclasses.asdict(s.model_settings)
    # a run's options change the run, not the models
    assert dataclasses.replace(s, min_snr=3.0, lam_sigma=4.0).model_settings == s.model_settings
    assert dataclasses.replace(s, depth_step_um=2.0).model_settings != s.model_settings


def test_a_stacks_rows_are_each_frame_localized_alone(small_case):
    case = small_case
    raw = case["sim"].raw
    bad = np.zeros_like(raw)
    stack = np.stack([raw, bad, np.roll(raw, 0, axis=0)])
    results = list(
        lz.localize_stack(stack, case["models"], case["grid"], case["camera"], keep_first=True)
    )
    assert [r.index for r in results] == [0, 1, 2]
    assert results[1].localization is None and "all zero" in results[1].error
    alone = _run(case)
    for r in (results[0], results[2]):
        t = r.table()
        assert np.array_equal(t["frame"], np.full(len(alone), r.index))
        for k, v in alone.table().items():
            np.testing.assert_array_equal(t[k], v)
    assert results[0].localization.lightfield is not None  # the first frame's kept
    assert results[2].localization.lightfield is None
    with pytest.raises(InputError, match="all zero"):
        list(
            lz.localize_stack(
                stack, case["models"], case["grid"], case["camera"], skip_failed=False
            )
        )
