"""Perturbations do what they say; hsm_eval --perturb sweeps end to end on the sample bag."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hsm_ros.cli.evaluate import main
from hsm_ros.evaluation.perturb import PERTURBATIONS, exposure, lighting, occlude, rotate, translate_y
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"


def _smooth(height: int = 120, width: int = 160) -> np.ndarray:
    noise = np.random.default_rng(0).uniform(0, 255, (height, width, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 3) * 3 - 255, 0, 255).astype(np.uint8)


def _dot(height: int = 121, width: int = 161, *, at: tuple[int, int]) -> np.ndarray:
    image = np.zeros((height, width), np.uint8)
    image[at[0] - 1:at[0] + 2, at[1] - 1:at[1] + 2] = 255
    return image


def _centroid(image: np.ndarray) -> np.ndarray:
    rows, columns = np.indices(image.shape)
    weight = image.astype(np.float64)
    return np.array([(rows * weight).sum(), (columns * weight).sum()]) / weight.sum()


def test_rotation_there_and_back_is_nearly_identity():
    image = _smooth()
    inner = (slice(10, -10), slice(10, -10))
    there = rotate(image, degrees=0.4)
    back = rotate(there, degrees=-0.4)
    moved = np.abs(there.astype(int) - image)[inner].mean()
    residual = np.abs(back.astype(int) - image)[inner].mean()
    assert moved > 1.0 and residual < moved / 3, (moved, residual)
    np.testing.assert_array_equal(rotate(image, degrees=0), image)


def test_rotation_is_about_the_centre_and_counter_clockwise():
    centre = (60, 80)
    assert np.allclose(_centroid(rotate(_dot(at=centre), degrees=3)), centre, atol=0.05)  # the centre stays
    row, column = _centroid(rotate(_dot(at=(60, 140)), degrees=3))  # 60 px right of the centre
    assert row == pytest.approx(60 - 60 * np.sin(np.radians(3)), abs=0.1)  # moves up as displayed
    assert column == pytest.approx(80 + 60 * np.cos(np.radians(3)), abs=0.1)


def test_y_translation_moves_content_down_by_subpixel_amounts():
    for pixels in (0.5, 1.5, 4.0):
        assert _centroid(translate_y(_dot(at=(60, 80)), pixels=pixels))[0] == pytest.approx(60 + pixels, abs=0.02)
    colour = _smooth()
    np.testing.assert_array_equal(translate_y(colour, pixels=2)[10:], colour[8:-2])


def test_occlusion_area_grows_centred_and_leaves_the_rest():
    image = np.zeros((120, 160, 3), np.uint8)
    previous = 0.0
    for area in (0.01, 0.05, 0.2, 0.5):
        occluded = occlude(image, area=area)
        grey = np.all(occluded == 128, axis=2)
        assert grey.mean() == pytest.approx(area, rel=0.1) and grey.mean() > previous
        rows, columns = np.nonzero(grey)
        assert (rows.min() + rows.max()) / 2 == pytest.approx(59.5, abs=1)
        assert (columns.min() + columns.max()) / 2 == pytest.approx(79.5, abs=1)
        assert not occluded[~grey].any()
        previous = grey.mean()
    np.testing.assert_array_equal(occlude(image, area=0), image)
    with pytest.raises(ValueError, match="1.5"):
        occlude(image, area=1.5)


def test_exposure_and_lighting():
    ramp = np.arange(256, dtype=np.uint8).reshape(16, 16)
    brighter = exposure(ramp, gain=2)
    assert brighter.flat[50] == 100 and brighter.flat[200] == 255  # doubled, then saturated
    curved = lighting(ramp, gamma=2)
    assert curved.flat[0] == 0 and curved.flat[255] == 255 and curved.flat[128] == round(255 * (128 / 255) ** 2)
    assert np.all(np.diff(curved.ravel().astype(int)) >= 0)  # monotonic: no order of intensities is lost
    with pytest.raises(ValueError, match="-1"):
        exposure(ramp, gain=-1)


def test_every_sweep_starts_unperturbed_and_subsamples_its_ends():
    image = _smooth(40, 60)
    for perturbation in PERTURBATIONS.values():
        np.testing.assert_array_equal(perturbation.apply(image, perturbation.levels[0]), image)
        assert not np.array_equal(perturbation.apply(image, perturbation.levels[-1]), image), perturbation.name
        picked = perturbation.subsampled(3)
        assert picked[0] == perturbation.levels[0] and picked[-1] == perturbation.levels[-1] and len(picked) == 3
    assert PERTURBATIONS["rotation"].levels[-1] == 0.4 and PERTURBATIONS["ytranslation"].levels[-1] == 4.0


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
def test_sweep_end_to_end_on_the_sample_bag(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main([str(SAMPLE), "--frames", "2", "--perturb", "all", "--levels", "2", "--max-disparity", "64",
                 "--precision", "fp32", "--out", str(out)])
    assert code == 0
    names = {"robustness.json", "robustness.md", *(f"robustness_{kind}.png" for kind in PERTURBATIONS)}
    assert {path.name for path in out.iterdir()} == names
    for kind in PERTURBATIONS:
        assert cv2.imread(str(out / f"robustness_{kind}.png")).shape[0] > 100
    report = json.loads((out / "robustness.json").read_text())
    assert report["frames"] == 2 and list(report["sweeps"]) == list(PERTURBATIONS)
    methods = {"stage 1", "stage 2", "stage 3", "SGBM2", "SGBM2 filled"}
    baseline = None
    for kind, result in report["sweeps"].items():
        assert result["levels"] == [PERTURBATIONS[kind].levels[0], PERTURBATIONS[kind].levels[-1]]
        assert set(result["methods"]) == methods
        for name, values in result["methods"].items():
            assert all(np.isfinite(values["avgerr"])) and all(0 <= bad <= 100 for bad in values["bad4"])
            expected = 100 * (values["avgerr"][-1] / values["avgerr"][0] - 1)
            assert result["relative_change_percent"][name]["avgerr"] == pytest.approx(expected)
        first = {name: values["avgerr"][0] for name, values in result["methods"].items()}
        assert baseline is None or first == baseline  # one unperturbed run shared by every sweep
        baseline = first
        assert result["methods"]["stage 3"]["density"] == [100.0, 100.0]
    assert baseline["stage 3"] < 5  # trained weights on the synthetic scene
    # A 4 px vertical error breaks the epipolar constraint: both methods get clearly worse.
    shifted = report["sweeps"]["ytranslation"]["methods"]
    assert shifted["SGBM2 filled"]["avgerr"][1] > 1.5 * shifted["SGBM2 filled"]["avgerr"][0]
    assert shifted["stage 3"]["bad4"][1] > shifted["stage 3"]["bad4"][0]
    markdown = (out / "robustness.md").read_text()
    assert "ytranslation, at 4 px against unperturbed: stage 1" in markdown and "| 0.4° |" in markdown
    assert "### lighting" in capsys.readouterr().out


def test_bad_levels_and_kinds(tmp_path, capsys):
    # precision: any (an error path)
    assert main([str(SAMPLE), "--random-weights", "--frames", "1", "--perturb", "rotation", "--levels", "1",
                 "--out", str(tmp_path / "sweep")]) == 1
    assert "at least 2 levels, got 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(SAMPLE), "--perturb", "fog"])
    assert "invalid choice: 'fog'" in capsys.readouterr().err
