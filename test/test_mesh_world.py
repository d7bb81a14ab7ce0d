"""The mesh world: exact ground truth (warping right by it gives left on visible Lambertian pixels),
occlusion masks that agree with rays cast from the right camera, view-dependent highlights, and
determinism per seed."""

import cv2
import numpy as np
import pytest
import trimesh

from hsm_ros.datasets.mesh_world import (
    Body,
    Material,
    MeshScene,
    Sky,
    driving_mesh_scene,
    floating_scene,
    render_mesh_pair,
)

pytestmark = pytest.mark.skipif(not trimesh.ray.has_embree, reason="embreex (Embree ray casting) is not installed; "
                                "its wheels are for x86_64")
SIZE = dict(width=256, height=192)
FOCAL, BASELINE = 0.8 * 256, 0.5


def _warp_error(frame, extra_shift: float = 0.0) -> np.ndarray:
    height, width = frame.ground_truth.shape
    columns = np.arange(width, dtype=np.float32)[None, :] - frame.ground_truth - extra_shift
    rows = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    warped = cv2.remap(frame.right.astype(np.float32), columns, rows, cv2.INTER_LINEAR)
    return np.abs(warped - frame.left.astype(np.float32)).mean(axis=-1)


def _interior(frame) -> np.ndarray:
    """Visible pixels away from depth edges (where interpolating the right view mixes two surfaces)."""
    kernel = np.ones((5, 5), np.uint8)
    flat = cv2.dilate(frame.ground_truth, kernel) - cv2.erode(frame.ground_truth, kernel) < 1.0
    return frame.nonoccluded & flat


@pytest.fixture(scope="module")
def scenes():
    return [floating_scene(rng=np.random.default_rng(seed), focal_length=FOCAL, baseline=BASELINE, max_disparity=64,
                           width=SIZE["width"]) for seed in (1, 2)] + \
        [driving_mesh_scene(rng=np.random.default_rng(3), nearest_m=FOCAL * BASELINE / 60)]


def test_warping_the_right_view_by_the_ground_truth_gives_the_left_on_lambertian_pixels(scenes):
    errors, wrong = [], []
    for scene in scenes:
        frame = scene.render(**SIZE, focal_length=FOCAL, baseline=BASELINE, lambertian=True)
        # Pixels with texture across: a textureless wall matches at any shift.
        grey = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY).astype(np.float32)
        textured = _interior(frame) & (np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0)) > 5)
        errors.append(_warp_error(frame)[textured])
        wrong.append(_warp_error(frame, 1.0)[textured])
    errors, wrong = np.concatenate(errors), np.concatenate(wrong)
    assert errors.size > 5000
    assert np.median(errors) < 1.0 and np.percentile(errors, 90) < 5.0, (np.median(errors), np.percentile(errors, 90))
    # A ground truth off by one pixel shows clearly in the same check.
    assert np.median(wrong) > 2 * np.median(errors) + 1.0, (np.median(wrong), np.median(errors))


def test_the_occlusion_mask_is_the_band_a_box_hides_from_the_right_camera(scenes):
    # A box 4 m away in front of a wall 8 m away: the right camera (0.5 m to the right) cannot
    # see the wall over the d_box - d_wall columns left of the box's left edge.
    box = trimesh.creation.box(extents=[1.0, 1.0, 0.2]).apply_translation([0.0, 0.0, 4.1])
    wall = trimesh.creation.box(extents=[40, 40, 0.2]).apply_translation([0, 0, 8.1])
    scene = MeshScene([Body(box, Material()), Body(wall, Material(texture="brick.png"))])
    frame = scene.render(**SIZE, focal_length=FOCAL, baseline=BASELINE)
    row = frame.nonoccluded[96]
    box_left = (SIZE["width"] - 1) / 2 - 0.5 / 4.0 * FOCAL  # the box's left edge, in columns
    band = FOCAL * BASELINE / 4.0 - FOCAL * BASELINE / 8.0
    hidden = np.flatnonzero(~row[int(np.ceil(FOCAL * BASELINE / 8.0)):]) + int(np.ceil(FOCAL * BASELINE / 8.0))
    assert hidden.min() == pytest.approx(box_left - band, abs=1.0) and hidden.max() == pytest.approx(box_left, abs=1.0)
    assert not row[: int(FOCAL * BASELINE / 8.0)].any()  # the right camera's image ends there
    assert row[int(box_left) + 2:].all()  # the box and the wall right of it are seen
    for scene in scenes:
        frame = scene.render(**SIZE, focal_length=FOCAL, baseline=BASELINE)
        depth = FOCAL * BASELINE / frame.ground_truth
        assert 0.01 < 1 - frame.nonoccluded[depth < 1000].mean() < 0.5  # occlusions exist, but not everywhere
        assert not frame.nonoccluded[np.isnan(frame.ground_truth)].any()  # the sky: unknown, never "seen"
    assert np.isnan(frame.ground_truth[:20]).mean() > 0.5  # the street's sky has no ground truth


def test_highlights_differ_between_the_views_and_lambertian_pixels_do_not():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0).apply_translation([0.2, 0.0, 5.0])
    wall = trimesh.creation.box(extents=[20, 20, 0.2]).apply_translation([0, 0, 9.0])
    sky = Sky(sun=np.array([0.0, 0.0, -1.0]), ambient=(0.2, 0.2, 0.2))  # behind the cameras: highlights face them
    matte, shiny = (Material(pattern="flat", tint=(0.8, 0.8, 0.8), specular=s, shininess=200.0) for s in (0.0, 1.0))
    errors = []
    for material in (matte, shiny):
        scene = MeshScene([Body(sphere, material, smooth=True), Body(wall, Material(texture="brick.png"))], sky)
        frame = scene.render(**SIZE, focal_length=FOCAL, baseline=0.3)
        on_sphere = _interior(frame) & (frame.ground_truth > FOCAL * 0.3 / 6.5)
        errors.append(_warp_error(frame)[on_sphere])
    assert np.percentile(errors[0], 99) < 3.0
    assert np.percentile(errors[1], 99) > 20.0, "the highlight sits at the same point in both views"


def test_deterministic_given_a_seed_and_filled_to_the_asked_disparity():
    one, two, other = (render_mesh_pair(np.random.default_rng(seed), **SIZE, max_disparity=48.0, driving_share=0.5)
                       for seed in (4, 4, 5))
    np.testing.assert_array_equal(one.left, two.left)
    np.testing.assert_array_equal(one.ground_truth, two.ground_truth)
    assert not np.array_equal(one.left, other.left)
    for frame in (one, other):
        assert frame.left.dtype == np.uint8 and frame.left.shape == (192, 256, 3)
        assert 0.4 * 48 < np.nanpercentile(frame.ground_truth, 99) and np.nanmax(frame.ground_truth) <= 48 * 1.05


def test_bad_materials_and_rigs_are_refused():
    with pytest.raises(ValueError, match="pattern must be one of .* got 'marble'"):
        Material(pattern="marble")
    with pytest.raises(ValueError, match="reflective in \\[0, 1\\], got 0.01, 0.0, 2"):
        Material(reflective=2)
    scene = MeshScene([Body(trimesh.creation.box(extents=[1, 1, 1]).apply_translation([0, 0, 4]), Material())])
    with pytest.raises(ValueError, match="got 8x8"):
        scene.render(width=8, height=8, focal_length=10.0, baseline=0.1)
