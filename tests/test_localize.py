"""Localization end to end on simulated frames: ground truth recovered, stages switchable,
bad input refused."""

import dataclasses

import numpy as np
import pytest

from lfmloc import localize as lz
from lfmloc.errors import InputError
from lfmloc.evaluate import evaluate
from lfmloc.grid import LensletGrid


def _truth(scene):
    return np.column_stack([scene.x_um, scene.y_um, scene.z_um])


def _run(case, raw=None, settings=None, **kw):
    return lz.localize(
        case["sim"].raw if raw is None else raw,
        case["optics"],
        case["grid"],
        case["settings"] if settings is None else settings,
        models=case["models"],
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
    ie, it = __import__("lfmloc.evaluate", fromlist=["match"]).match(
        res.positions, _truth(small_case["scene"])
    )
    rel = res.brightness[ie] / small_case["scene"].brightness[it]
    assert np.all(np.abs(rel - 1) < 0.15), rel
    assert np.all(res.score > lz.Settings().min_snr)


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
        res = _run(small_case, settings=st)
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


def test_positions_follow_the_sensor_frame_under_rotation(small_case, scope):
    """Moving the whole scene by a known amount moves every estimate by the same amount."""
    from lfmloc.simulate import Camera, Scene, simulate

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
    from lfmloc.simulate import Camera, Scattering, simulate

    sim = simulate(
        small_case["optics"], small_case["scene"], 11, grid=small_case["grid"],
        camera=Camera(), scattering=Scattering(),
    )  # fmt: skip
    res = _run(small_case, raw=sim.raw)
    ev = evaluate(res.positions, _truth(small_case["scene"]))
    assert ev.recall == 1.0 and ev.precision == 1.0, ev.table()
    assert ev.rmse_3d_um < 1.0, ev.table()


def test_small_cells_are_found_by_the_small_ball_hypothesis(small_case):
    from lfmloc.simulate import Camera, Scene, simulate

    scene = Scene([3.2], [-5.0], [3.4], [1.0], [5e4])  # a 2 um cell against r* = 5 um
    sim = simulate(small_case["optics"], scene, 3, grid=small_case["grid"], camera=Camera())
    res = _run(small_case, raw=sim.raw)
    ev = evaluate(res.positions, _truth(scene))
    assert ev.tp == 1 and ev.fp == 0, ev.table()
    assert ev.rmse_3d_um < 0.5, ev.table()
    assert res.model_radius_um[0] == small_case["settings"].small_radius_um
    # the r* ball alone explains too little of it: the cell would be rejected
    only_big = dataclasses.replace(small_case["settings"], small_radius_um=None)
    models = lz.prepare(small_case["optics"], only_big)
    assert len(lz.localize(sim.raw, small_case["optics"], small_case["grid"], only_big,
                           models=models)) == 0  # fmt: skip


def test_empty_field_gives_no_cells(small_case):
    from lfmloc.simulate import Camera, Scene, simulate

    sim = simulate(
        small_case["optics"], Scene([], [], [], [], []), 3, grid=small_case["grid"],
        camera=Camera(),
    )  # fmt: skip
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
        (lambda r: r.astype(float) - 130.0, "negative"),
        (lambda r: np.random.default_rng(0).poisson(300, r.shape).astype(np.uint16),
         "no micro-images"),
    ],
)  # fmt: skip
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
            lz.localize(small_case["sim"].raw, small_case["optics"], bad,
                        small_case["settings"], models=small_case["models"])  # fmt: skip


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


def test_detect_finds_planted_peaks():
    """Two isolated blobs of coefficients give two candidates at their centroids."""
    kk, ll, mm = 20, 20, 41
    depths = np.linspace(-20, 20, mm)
    ch = np.zeros((kk, ll, mm))
    cv = np.zeros((kk, ll, mm))
    for k, l, m, b in ((5, 6, 10, 100.0), (14, 12, 30, 60.0)):
        ch[k, l, m] = b
        ch[k, l + 1, m] = b / 2  # centroid at l + 1/3
        cv[k, l, m] = b
        cv[k, l + 1, m] = b / 2
    c = lz.detect(ch, cv, depths, threshold=0.05)
    assert len(c) == 2
    assert np.allclose(c[0, :3], [5, 6 + 1 / 3, depths[10]], atol=1e-6)
    assert np.allclose(c[1, :3], [14, 12 + 1 / 3, depths[30]], atol=1e-6)
    assert np.isclose(c[0, 4], 150.0)  # photons of the first blob
