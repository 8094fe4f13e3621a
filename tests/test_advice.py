"""What calibrate and fit-psf advise when the data disagree with the optics or are too few."""

import re
import warnings
from types import SimpleNamespace

import pytest

from lfmloc.decode.microimage import FillMismatchWarning, check_fill
from lfmloc.localize.instrument import too_few_beads
from lfmloc.optics import Microscope


def test_fill_advice_names_the_focal_length_that_explains_the_fill():
    scope = Microscope.preset()
    measured = 1.1 * scope.micro_image_fill / 0.95  # well beyond the tolerance
    with pytest.warns(FillMismatchWarning, match="lenslet_focal_length_um") as rec:
        assert not check_fill(measured, scope)
    f_ml = float(re.search(r"lenslet focal length of (\d+) um", str(rec[0].message)).group(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_fill(measured, scope.replace(lenslet_focal_length_um=f_ml))


def _fit(x_um, snr):
    return SimpleNamespace(
        x_lenslet_um=x_um, y_lenslet_um=0.0, brightness=100.0 * snr, snr=snr, z_um=0.0
    )


def test_too_few_beads_says_what_it_found_and_what_helps():
    lf = SimpleNamespace(optics=Microscope.preset())
    p = lf.optics.lenslet_pitch_specimen_um
    fits = [_fit(0.0, 30.0), _fit(20 * p, 12.0), _fit(21 * p, 8.0)]  # the last two are close
    msg = too_few_beads(fits, lf, 50.0)
    assert msg.startswith("only 0 isolated beads")
    assert "of the 3 beads found, 0 reach that SNR (the best 30)" in msg
    assert "1 without a bright neighbour" in msg  # 20p and 21p mix their light
    assert "larger field of view" in msg and "lower --min-snr (e.g. 15)" in msg
    assert "\n" not in msg
    assert "found, 0 reach" in too_few_beads([], lf, 50.0).replace("of the 0 beads ", "")
