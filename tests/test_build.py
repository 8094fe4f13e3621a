"""The one-time model build: the shortcuts that make it fast give the same models.

Threads (lfmloc.parallel), opposite depths sharing their native-plane field,
and ball slices shared between balls must not change a single number beyond
float32 rounding; an aberration that breaks the mirror symmetry must not take
the shortcut."""

import numpy as np
import pytest

from lfmloc import forward, parallel
from lfmloc.errors import InputError


def _rel(a, b):
    return float(np.linalg.norm(a.astype(float) - b) / np.linalg.norm(b))


def test_opposite_depths_share_their_field_and_give_each_depths_own_patterns(scope):
    depths = np.array([-4.0, -1.0, 0.0, 1.0, 4.0])
    together = forward.pattern_stack(scope, depths, 3, cache=False)
    for m, z in enumerate(depths):
        alone = forward.pattern_stack(scope, np.array([z]), 3, cache=False)
        assert np.array_equal(together.unique[m], alone.unique[0])
    # the light field is not symmetric about the native plane: the shortcut shares the
    # field, not the patterns
    assert _rel(together.unique[0], together.unique[4]) > 0.1
    # spherical aberration (complex in the pupil) breaks U(-z) = conj(U(z)): no sharing
    sph = scope.replace(zernike_rad=((11, 0.8),))
    together = forward.pattern_stack(sph, np.array([-4.0, 4.0]), 3, cache=False)
    alone = forward.pattern_stack(sph, np.array([4.0]), 3, cache=False)
    assert np.array_equal(together.unique[1], alone.unique[0])


def test_threads_give_the_serial_build(scope, monkeypatch, tmp_path):
    depths = np.arange(-3.0, 3.5, 1.0)
    stacks = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("LFMLOC_WORKERS", workers)
        monkeypatch.setenv("LFMLOC_CACHE_DIR", str(tmp_path / workers))
        points = forward.pattern_stack(scope, depths, 3)
        balls = forward.source_stack(scope, depths, 2.0, 3)
        stacks[workers] = (points, balls)
    for a, b in zip(stacks["1"], stacks["2"], strict=True):
        assert np.array_equal(a.radius_lenslets, b.radius_lenslets)
        for u, v in zip(a.unique, b.unique, strict=True):
            assert np.array_equal(u, v)
    assert parallel.fft_workers() == -1  # restored after the threads


def test_shared_slices_give_each_ball_rendered_alone(scope):
    # balls on every lattice depth and at half steps (sharing fewer slices),
    # against each ball summed directly from its weights
    n = 3
    step = scope.lenslet_pitch_specimen_um / n
    for depths in (np.arange(-2.0, 2.5, 1.0), np.arange(-1.5, 2.0, 0.5)):
        stack = forward.source_stack(scope, depths, 2.0, n, cache=False)
        need = forward.stack_depths(depths, 2.0, 1.0)
        points = forward.pattern_stack(scope, need, n, cache=False)
        q = stack.samples_per_lenslet
        for m, z in enumerate(depths):
            reach = int(stack.radius_lenslets[m])
            for i, (ua, ub) in enumerate(forward.stored_offset_pairs(scope, n)):
                w = forward.ball_weights(scope, points.depths_um, n, ub * step, ua * step, z, 2.0)
                img = np.zeros(((2 * reach + 1) * q,) * 2)
                forward.render_weights(points, w, img, (-reach, -reach))
                assert _rel(stack.unique[m][i], forward.blur_as_rectified(img)) < 1e-5


@pytest.mark.parametrize("n, step_um", [(3, 1.0), (7, 2.0)])
def test_a_radius_0_source_stack_holds_the_point_patterns_themselves(scope, n, step_um):
    """Points (the point dictionary's and the bead fit's stacks) sit on lattice nodes: each is
    the node's own pattern, blurred, not a disc of its neighbours (with 7 offsets and 2 um
    depth steps a surface ramp one depth step wide would reach the lateral neighbours)."""
    depths = np.arange(-2.0, 2.5, step_um)
    stack = forward.source_stack(scope, depths, 0.0, n, cache=False)
    points = forward.pattern_stack(scope, depths, n, cache=False)
    q = stack.samples_per_lenslet
    for m in range(len(depths)):
        reach = int(stack.radius_lenslets[m])
        for i, (ua, ub) in enumerate(forward.stored_offset_pairs(scope, n)):
            a, b = int(ua + (n - 1) / 2), int(ub + (n - 1) / 2)
            pat = points.pattern(m, a, b)
            img = np.zeros(((2 * reach + 1) * q,) * 2)
            o = (reach - int(points.radius_lenslets[m])) * q
            if o >= 0:
                img[o : o + pat.shape[0], o : o + pat.shape[1]] = pat
            else:
                img = pat[-o : o or None, -o : o or None]
            assert _rel(stack.unique[m][i], forward.blur_as_rectified(img)) < 1e-5


def test_swept_balls_with_strides_give_each_ball_rendered_alone(scope, monkeypatch):
    """The nested-disc sweep with every other lattice depth integrated on every other point
    (what fine lattices get far from focus) against each ball summed from its own weights."""
    n, r = 3, 2.0
    step = scope.lenslet_pitch_specimen_um / n

    def strides(optics, depths_um, n_offsets):
        return np.where(np.round(np.asarray(depths_um)) % 2 == 0, 2, 1)

    monkeypatch.setattr(forward.balls.sweep, "ball_strides", strides)
    depths = np.arange(-2.0, 2.5, 1.0)
    stack = forward.source_stack(scope, depths, r, n, cache=False)
    points = forward.pattern_stack(scope, forward.stack_depths(depths, r, 1.0), n, cache=False)
    q = stack.samples_per_lenslet
    for m, z in enumerate(depths):
        reach = int(stack.radius_lenslets[m])
        for i, (ua, ub) in enumerate(forward.stored_offset_pairs(scope, n)):
            st = strides(scope, points.depths_um, n)
            w, total = forward.ball_weights_raw(
                scope, points.depths_um, n, ub * step, ua * step, z, r, strides=st
            )
            assert any(e[5] > 1.0 for e in w)  # the strided slices are in it (weights up to 4)
            img = np.zeros(((2 * reach + 1) * q,) * 2)
            forward.render_weights(points, w, img, (-reach, -reach), scale=1.0 / total)
            assert _rel(stack.unique[m][i], forward.blur_as_rectified(img)) < 1e-5


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_a_bad_worker_count_is_refused(monkeypatch, value):
    monkeypatch.setenv("LFMLOC_WORKERS", value)
    with pytest.raises(InputError, match="LFMLOC_WORKERS"):
        parallel.n_workers()


def test_split_balances_and_keeps_runs():
    costs = [9.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 9.0]
    for contiguous in (True, False):
        groups = parallel.split(costs, 2, contiguous)
        assert sorted(i for g in groups for i in g) == list(range(len(costs)))
        totals = [sum(costs[i] for i in g) for g in groups]
        assert max(totals) - min(totals) <= 2.0
        if contiguous:
            assert all(g == list(range(g[0], g[-1] + 1)) for g in groups)


def test_fine_lattices_integrate_far_slices_on_every_other_point(scope):
    # 60x / 1.2 NA water immersion, 100 um lenslets: a 0.33 um source lattice
    guv = scope.replace(
        magnification=60.0,
        numerical_aperture=1.2,
        medium_index=1.35,
        wavelength_um=0.593,
        lenslet_pitch_um=100.0,
    )
    n, r = 5, 1.5
    assert np.all(forward.ball_strides(scope, np.arange(-60.0, 61.0), n) == 1)  # 1 um lattice
    strides = forward.ball_strides(guv, np.arange(-2.0, 11.0), n)
    assert np.all(strides[:5] == 1) and np.all(strides[8:] == 2)  # |z| <= 2, z >= 6
    for z, tol in ((0.0, 1e-5), (8.0, 5e-3)):
        depths = forward.stack_depths(np.array([z]), r, 1.0)
        points = forward.pattern_stack(guv, depths, n, cache=False)
        if z:
            full, _ = forward.ball_weights_raw(guv, depths, n, 0.0, 0.0, z, r)
            strides = forward.ball_strides(guv, depths, n)
            coarse, _ = forward.ball_weights_raw(guv, depths, n, 0.0, 0.0, z, r, strides=strides)
            assert len(coarse) < 0.4 * len(full)
        stack = forward.source_stack(guv, np.array([z]), r, n, points=points, cache=False)
        q, reach = stack.samples_per_lenslet, int(stack.radius_lenslets[0])
        w = forward.ball_weights(guv, depths, n, 0.0, 0.0, z, r)
        img = np.zeros(((2 * reach + 1) * q,) * 2)
        forward.render_weights(points, w, img, (-reach, -reach))
        assert _rel(stack.unique[0][0], forward.blur_as_rectified(img)) < tol


def test_a_failing_task_cancels_the_rest_and_stops_the_running_ones():
    import threading
    import time

    ran = []

    def task(i, stop):
        if i == 0:
            raise ValueError("depth 0 failed")
        for _ in range(200):  # a long task that checks for the stop between steps
            if stop.is_set():
                ran.append(("stopped", i))
                return
            time.sleep(0.005)
        ran.append(("done", i))

    t = time.perf_counter()
    with pytest.raises(ValueError, match="depth 0 failed"):
        parallel.run(task, [(i,) for i in range(20)], 2, with_stop=True)
    assert time.perf_counter() - t < 0.9  # not the 20 x 1 s the tasks would take
    assert len(ran) <= 2 and all(kind == "stopped" for kind, _ in ran)
    assert threading.active_count() < 10
