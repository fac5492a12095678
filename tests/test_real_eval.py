"""The tracker on annotated real data, through the stages' own nodes and wire codec (``irisnav eval --real``):
floors on the validation splits (never trained or tuned on), so a regression on real eyes fails CI. The figures
the floors sit under are in the closing notes of the real-eyes issue; the floors leave a margin for the
machine-to-machine differences of a float pipeline, not for a worse tracker."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from irisnav.evalreal import evaluate_real
from irisnav.realdata import View
from services.fit.config import FitConfig

REAL = Path(__file__).parent / "data" / "real"


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    sheet = tmp_path_factory.mktemp("real") / "photos.png"
    figs = evaluate_real(REAL / "photos.json", None, ["val"], sheet=sheet, progress=False)
    assert sheet.exists()
    return figs["photos/val"]


@pytest.fixture(scope="module")
def photos_mono() -> dict[str, Any]:
    """The same photos delivered as a mono8 camera's (capture, detect and fit with no colour to lean on)."""
    return evaluate_real(REAL / "photos.json", None, ["val"], progress=False, view=View("mono"))["photos/val@mono"]


@pytest.fixture(scope="module")
def surgery() -> dict[str, Any]:
    return evaluate_real(REAL / "surgery.json", None, ["val"], progress=False)


@pytest.fixture(scope="module")
def surgery_quarter() -> dict[str, Any]:
    """The operation seen turned a quarter (a temporal rather than a superior approach): lids and drapes left and
    right of the iris; the fit, by default, runs such an eye opening transposed, without the eye prior."""
    return evaluate_real(REAL / "surgery.json", None, ["val"], progress=False, view=View("quarter"),
                         fit_config=FitConfig())


def test_real_photos_validation_floors(photos: dict[str, Any]) -> None:
    assert photos["images"] == 16
    assert photos["found_rate"] >= FLOORS["photos"]["found_rate"], photos
    assert photos["precision"] >= FLOORS["photos"]["precision"], photos
    assert photos["centre_err_px"]["median"] <= FLOORS["photos"]["centre_err_median_px"], photos


def test_real_photos_seen_by_a_mono_camera_validation_floors(photos_mono: dict[str, Any]) -> None:
    assert photos_mono["images"] == 16
    assert photos_mono["found_rate"] >= FLOORS["photos_mono"]["found_rate"], photos_mono
    assert photos_mono["precision"] >= FLOORS["photos_mono"]["precision"], photos_mono
    assert photos_mono["centre_err_px"]["median"] <= FLOORS["photos_mono"]["centre_err_median_px"], photos_mono


def test_real_surgery_validation_floors(surgery: dict[str, Any]) -> None:
    val = surgery["surgery-cataract/val"]
    assert val["images"] == 26
    assert val["found_rate"] >= FLOORS["surgery"]["found_rate"], val
    assert val["precision"] >= FLOORS["surgery"]["precision"], val
    assert val["centre_err_px"]["median"] <= FLOORS["surgery"]["centre_err_median_px"], val
    jitter = surgery["surgery-cataract/sequence"]["jitter_px"]
    assert jitter["median"] is not None and jitter["median"] <= FLOORS["surgery"]["jitter_median_px"], jitter
    # what the arm follows, the pose's filtered centre, is steadier than the fit's ellipse
    pose = surgery["surgery-cataract/sequence"]["pose_jitter_px"]
    assert pose["median"] is not None and pose["median"] <= FLOORS["surgery"]["pose_jitter_median_px"], pose
    assert pose["median"] < jitter["median"] and pose["pairs"] >= 150, (pose, jitter)


def test_real_surgery_turned_a_quarter_validation_floors(surgery_quarter: dict[str, Any]) -> None:
    val = surgery_quarter["surgery-cataract/val@quarter"]
    assert val["images"] == 26
    assert val["found_rate"] >= FLOORS["surgery_quarter"]["found_rate"], val
    assert val["precision"] >= FLOORS["surgery_quarter"]["precision"], val


#: measured (this model, these settings): photos val found 0.688, precision 0.846, centre error median 1.44 px;
#: surgery val found 1.000, precision 1.000, centre error median 4.8 px, sequence jitter median 0.55 px (before a
#: straight run's stray edges were left out of its line: 0.962 / 1.000 / 4.1 px / 0.52 px, and on the training
#: frames 3.9 px, now 2.5 px; with the inlier distance at 0.02 r the track had crept under the knife, 28.9 px). Before
#: the fit left out straight edges (the knife's, the drape's): surgery found 1.000 but 21.4 px off (the knife's
#: edge taken for the limbus' right arc), jitter 0.50-0.52 px; the frame lost now is a moving eye's whose fit
#: disagrees with the tracked eyeball centre (the pose publishes it untracked). Before the fit's pupil checks and
#: video track: photos 0.625 / 0.667 / 1.32 px, surgery 0.923 / 0.960 / 13.2 px. The floors allow one image's flip
#: (machine-to-machine float differences). The issue's targets met: surgery found and precision; not yet: surgery
#: jitter 0.5 px (0.52), photos found 0.90 and precision 0.98 (the detector boxes a dark iris's pupil
#: on "james": the fit loses most of those now rather than track them, but cannot find the limbus outside a crop
#: cut to the pupil). The photos as a mono8 camera delivers them (``--view mono``): found 0.625, precision 0.667,
#: 2.25 px (colour's fit channel no longer picks the iris out: two fits more on a too-small box, tracked wrong).
#: Since the fit tries the detector's box grown 1.3 times (a larger boundary around its fit, iris between): photos
#: 0.750 / 0.923 / 1.44 px, mono 0.688 / 0.733 / 2.11 px. Turned a quarter (``--view quarter``) the surgery block is
#: found 0.692 with precision 1.000 with the fit set up for a camera on its side (``upright_ratio`` 1.15: an eye
#: opening taller than wide is fitted transposed); 0.385 / 0.385 without (the lid band and the lateral sectors
#: expect lids above and below). Since the fit also tries the box widened to one side and detect's crop is the iris
#: box grown by 0.5: photos 0.812 / 0.929 / 1.48 px (12-13 found over RANSAC seeds 0-3), mono 0.688 / 0.786 / 1.56
#: px, surgery 1.000 / 1.000 / 4.5 px, jitter 0.51 px; the quarter-turned block with upright_ratio 0.692 / 1.000.
#: Since a turned view is fitted without the eye prior and upright_ratio is on by default: the quarter-turned block
#: 0.962 / 0.962 (25 of 26; the training frames 33 of 34, centre error median 4.5 px against 34 with the prior).
#: Since the pose publishes a pose under 0.01 confidence untracked: photos 0.812 / 1.000 / 1.53 px (james2_r's
#: pupil, at 3e-46, lost), mono 0.688 / 0.846 / 1.49 px; the pose's filtered centre's jitter 0.386 px (the fit's
#: ellipse 0.508).
#: Since fit looks for the limbus around a box that may hold a pupil (pupil_box_grow; detect's crop wider then): photos
#: 0.938 / 1.000 / 1.59 px (james1_l and james2_l found; 13-15 found, 0-1 wrong over seeds 0-3), mono 0.688 / 0.917 /
#: 1.41 px (11-13 found, 0-1 wrong); surgery unchanged.
FLOORS: dict[str, dict[str, float]] = {
    "photos": {"found_rate": 0.8, "precision": 0.92, "centre_err_median_px": 1.7},
    "photos_mono": {"found_rate": 0.62, "precision": 0.84, "centre_err_median_px": 2.6},
    "surgery": {"found_rate": 0.92, "precision": 0.96, "centre_err_median_px": 7.0, "jitter_median_px": 0.65,
                "pose_jitter_median_px": 0.45},
    "surgery_quarter": {"found_rate": 0.85, "precision": 0.9},
}
