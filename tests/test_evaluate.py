"""Matching and metrics against brute force and hand-worked cases."""

import itertools
import json

import numpy as np
import pytest

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import InputError
from lfmloc.localize.evaluate import efficiency, evaluate, match


def _brute(e, t, gate):
    """Most pairs within the gate, then the least total distance: by enumeration."""
    d = np.linalg.norm(e[:, None] - t[None], axis=2)
    best = (0, 0.0)
    n = min(len(e), len(t))
    for k in range(n, 0, -1):
        for es in itertools.combinations(range(len(e)), k):
            for ts in itertools.permutations(range(len(t)), k):
                dd = d[list(es), list(ts)]
                if np.all(dd <= gate):
                    tot = dd.sum()
                    if best[0] < k or tot < best[1] - 1e-12:
                        best = (k, tot)
        if best[0] == k:
            break
    return best


@pytest.mark.parametrize("seed", range(12))
def test_matching_is_the_optimal_gated_assignment(seed):
    rng = np.random.default_rng(seed)
    e = rng.uniform(0, 30, size=(rng.integers(1, 5), 3))
    t = rng.uniform(0, 30, size=(rng.integers(1, 5), 3))
    ie, it = match(e, t, 10.0)
    n, tot = _brute(e, t, 10.0)
    assert len(ie) == n
    if n:
        assert np.isclose(np.linalg.norm(e[ie] - t[it], axis=1).sum(), tot)
        assert len(set(ie)) == len(ie) and len(set(it)) == len(it)


def test_metrics_on_a_worked_example():
    truth = np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0], [100, 100, 0]])
    est = np.array([[1.0, -2, 0.5], [50, 3, -1.5], [0, 50, 30], [200, 0, 0], [100, 101, 0]])
    ev = evaluate(est, truth, max_dist_um=10.0)
    # pairs: (0,0), (1,1), (4,3); est 2 is 30 um off in z (gated out), est 3 has no partner
    assert (ev.tp, ev.fp, ev.fn) == (3, 2, 1)
    assert np.isclose(ev.precision, 3 / 5) and np.isclose(ev.recall, 3 / 4)
    assert np.isclose(ev.f1, 2 * 3 / (2 * 3 + 2 + 1))
    assert np.isclose(ev.jaccard, 3 / 6)
    assert np.isclose(ev.rmse_x_um, np.sqrt((1 + 0 + 0) / 3))
    assert np.isclose(ev.rmse_y_um, np.sqrt((4 + 9 + 1) / 3))
    assert np.isclose(ev.rmse_z_um, np.sqrt((0.25 + 2.25 + 0) / 3))
    assert np.isclose(ev.rmse_3d_um, np.sqrt((1 + 4 + 0.25 + 9 + 2.25 + 1) / 3))
    assert np.isclose(ev.bias_y_um, (-2 + 3 + 1) / 3)
    assert "RMSE x, y, z" in ev.table()


def test_empty_sets():
    none = np.zeros((0, 3))
    ev = evaluate(none, np.array([[0.0, 0, 0]]))
    assert (ev.tp, ev.fn, ev.recall, ev.precision) == (0, 1, 0.0, 0.0)
    assert np.isnan(ev.rmse_x_um)
    ev = evaluate(none, none)
    assert ev.precision == ev.recall == 1.0


def test_bad_input():
    with pytest.raises(InputError, match="shape"):
        evaluate(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(InputError, match="NaN"):
        evaluate(np.full((1, 3), np.nan), np.zeros((1, 3)))
    with pytest.raises(InputError, match="max_dist_um"):
        match(np.zeros((1, 3)), np.zeros((1, 3)), -1.0)


# ----------------------------------------------------------------------------- efficiency
def test_efficiency_matches_the_challenges_published_example():
    # Sage et al. 2019: JI 0.91204 and RMSE 32.077 nm with alpha = 1 / nm give E = 66.7 %
    assert abs(efficiency(0.91204, 32.077, 1.0) - 66.7) < 0.05
    assert efficiency(1.0, 0.0, 0.5) == 100.0
    assert np.isnan(efficiency(0.5, float("nan"), 1.0))


def test_efficiency_is_100_for_a_perfect_match_and_falls_as_errors_grow():
    rng = np.random.default_rng(1)
    truth = rng.uniform(-100, 100, size=(20, 3))
    perfect = evaluate(truth, truth)
    assert perfect.efficiency_lateral == perfect.efficiency_axial == 100.0
    assert perfect.efficiency_mean == 100.0
    lat, ax = [], []
    for err_um in (0.001, 0.005, 0.02, 0.05):
        ev = evaluate(truth + err_um * rng.standard_normal(truth.shape), truth)
        assert ev.jaccard == 1.0
        lat.append(ev.efficiency_lateral)
        ax.append(ev.efficiency_axial)
        mean = (ev.efficiency_lateral + ev.efficiency_axial) / 2
        assert ev.efficiency_mean == pytest.approx(mean)
    assert np.all(np.diff(lat) < 0) and np.all(np.diff(ax) < 0)
    # a false positive lowers it too (through the Jaccard index)
    extra = evaluate(np.vstack([truth, [[500.0, 500, 0]]]), truth)
    assert extra.jaccard < 1 and extra.efficiency_lateral < 100.0


def test_efficiency_uses_decodes_lateral_and_axial_rmse_in_nm():
    truth = np.array([[0.0, 0, 0], [50, 0, 0], [0, 50, 0], [100, 100, 0]])
    est = np.array([[1.0, -2, 0.5], [50, 3, -1.5], [0, 50, 30], [200, 0, 0], [100, 101, 0]])
    ev = evaluate(est, truth, max_dist_um=10.0)
    # lateral RMSE = sqrt(mean(dx^2 + dy^2)) over the matched pairs, axial = RMSE of z
    assert np.isclose(ev.rmse_lateral_um, np.sqrt((1 + 4 + 9 + 1) / 3))
    assert np.isclose(ev.rmse_lateral_um**2, ev.rmse_x_um**2 + ev.rmse_y_um**2)
    jac = 3 / 6
    lat = 100 - np.sqrt((100 * (1 - jac)) ** 2 + (1.0 * 1000 * ev.rmse_lateral_um) ** 2)
    ax = 100 - np.sqrt((100 * (1 - jac)) ** 2 + (0.5 * 1000 * ev.rmse_z_um) ** 2)
    assert np.isclose(ev.efficiency_lateral, lat) and np.isclose(ev.efficiency_axial, ax)
    assert np.isclose(ev.efficiency_mean, (lat + ax) / 2)
    assert "efficiency lat, ax, mean (%)" in ev.table()
    assert np.isnan(evaluate(np.zeros((0, 3)), truth).efficiency_mean)


def test_evaluate_prints_the_efficiencies_and_json_has_them(tmp_path, capsys):
    a, b, far = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "far.csv"
    lio.write_table(
        a,
        {"x_um": np.array([0.0, 20.0]), "y_um": np.array([0.0, 0.0]), "z_um": np.array([0.0, 0.0])},
    )
    lio.write_table(
        b,
        {
            "x_um": np.array([0.01, 20.0]),
            "y_um": np.array([0.0, 0.0]),
            "z_um": np.array([0.02, 0.0]),
        },
    )
    lio.write_table(
        far, {"x_um": np.array([99.0]), "y_um": np.array([0.0]), "z_um": np.array([0.0])}
    )
    assert main(["evaluate", str(a), str(b)]) == 0
    assert "efficiency lat, ax, mean (%)" in capsys.readouterr().out

    def parsed(*files):
        assert main(["evaluate", *map(str, files), "--json"]) == 0
        text = capsys.readouterr().out
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"invalid JSON {c}"))

    ev = parsed(a, b)
    lat_nm = np.sqrt(10.0**2 / 2)  # one pair 10 nm off in x, one exact
    assert ev["efficiency_lateral"] == pytest.approx(100 - lat_nm)
    assert ev["efficiency_axial"] == pytest.approx(100 - 0.5 * np.sqrt(20.0**2 / 2))
    assert ev["efficiency_mean"] == pytest.approx(
        (ev["efficiency_lateral"] + ev["efficiency_axial"]) / 2
    )
    none = parsed(a, far)  # nothing matched: NaN efficiencies are null
    assert none["efficiency_lateral"] is None and none["efficiency_mean"] is None
