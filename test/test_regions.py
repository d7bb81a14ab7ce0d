"""Regions of interest without ROS: the crop that covers a region (hsm_ros.regions), the search
range it gets, merging, and the anytime rule that fits each region inside the frame's deadline
whole (hsm_ros.anytime.refine_in_time and the controller's reserve), on a fake clock."""

from __future__ import annotations

import numpy as np
import pytest
from anytime_harness import FakeClock, Publisher, Stage

from hsm_ros.anytime import (
    AnytimeController,
    AnytimeSettings,
    RegionTask,
    StageCostEstimator,
    refine_in_time,
    reserve_s,
)
from hsm_ros.messages import InputError, rosbags_messages, typestore
from hsm_ros.messages.regions import region_from_roi, regions_from_polygon
from hsm_ros.model.layout import MatchResult
from hsm_ros.regions import (
    CROP_MULTIPLE,
    RefinedRegion,
    Region,
    bounding_box,
    crop_for,
    merge,
    region_jobs,
    region_range,
    regions_only,
)


# --- geometry ----------------------------------------------------------------------------------
def test_a_crop_reaches_the_search_range_left_of_the_region_and_the_margin_around_it():
    """Bug caught: the crop starting at the region's left edge less the margin only (the search
    range forgotten), so the region's pixels cannot see their matches in the right view."""
    region = Region(x=500, y=300, width=100, height=60)
    crop = crop_for(region, image_size=(720, 1280), search_range=128, margin=32)
    assert crop.x0 <= 500 - 128 - 32 and crop.x1 >= 600 + 32
    assert crop.y0 <= 300 - 32 and crop.y1 >= 360 + 32
    height, width = crop.size
    assert height % CROP_MULTIPLE == 0 and width % CROP_MULTIPLE == 0
    local = crop.region
    assert (local.x + crop.x0, local.y + crop.y0, local.width, local.height) == (500, 300, 100, 60)


def test_a_crop_stays_inside_the_image_and_a_region_outside_it_is_refused():
    crop = crop_for(Region(x=10, y=5, width=50, height=40), image_size=(100, 200), search_range=256, margin=32)
    assert (crop.x0, crop.y0) == (0, 0) and crop.x1 <= 200 and crop.y1 <= 100
    clipped = crop_for(Region(x=180, y=90, width=50, height=40), image_size=(100, 200), search_range=64, margin=8)
    assert clipped.region.width == 20 and clipped.region.height == 10
    with pytest.raises(ValueError, match="outside the 200x100 image"):
        crop_for(Region(x=300, y=0, width=10, height=10), image_size=(100, 200), search_range=64, margin=8)
    with pytest.raises(ValueError, match="positive size, got x 1, y 2, 0x5"):
        Region(x=1, y=2, width=0, height=5)


def test_a_region_searches_what_the_frames_answer_says_it_needs():
    """Bug caught: the frame's whole range for every region, which costs a far object's crop the
    range it does not need (the percentile of the answer inside the region is what sets it)."""
    answer = np.full((100, 200), 80.0, np.float32)
    answer[20:40, 20:60] = 10.0
    answer[20, 20] = np.inf  # rejected pixels say nothing
    far = Region(x=20, y=20, width=40, height=20)
    assert region_range(far, answer, frame_range=256) == pytest.approx(10 * 1.25 + 16)
    assert region_range(Region(x=100, y=50, width=40, height=40), answer, frame_range=100) == 100  # capped
    assert region_range(Region(x=0, y=0, width=5, height=5, max_disparity=40), answer, frame_range=256) == 40
    assert region_range(far, None, frame_range=256) == 256


def test_a_crop_covers_what_the_network_searches_not_only_what_the_region_needs():
    """Bug caught: the crop reaching left by the range the region needs (37 px) while the network
    searches 128: a weakly textured far object then matched the crop's zeros, 70 px off."""
    answer = np.full((200, 800), 20.0, np.float32)
    region = Region(x=500, y=80, width=20, height=16)
    [job] = region_jobs([region], image_size=(200, 800), answer=answer, frame_range=256, margin=32,
                        order="given", searched=lambda needed: max(128.0, needed))
    assert job.search_range == pytest.approx(20 * 1.25 + 16)
    assert job.crop.x0 <= 500 - 128 - 32


def test_regions_are_tried_farthest_first_or_as_given():
    answer = np.full((200, 400), 100.0, np.float32)
    answer[:, 300:] = 8.0
    near, far = Region(x=10, y=10, width=50, height=50), Region(x=320, y=10, width=50, height=50)
    outside = Region(x=500, y=10, width=10, height=10)
    by_disparity = region_jobs([near, far, outside], image_size=(200, 400), answer=answer, frame_range=256, margin=16,
                               order="disparity")
    assert [job.region for job in by_disparity] == [far, near]  # the one outside left out
    given = region_jobs([near, far], image_size=(200, 400), answer=answer, frame_range=256, margin=16, order="given")
    assert [job.region for job in given] == [near, far]
    with pytest.raises(ValueError, match="order must be one of disparity, given, got 'size'"):
        region_jobs([near], image_size=(200, 400), answer=answer, frame_range=256, margin=16, order="size")


def _result(disparity: np.ndarray, stage: int = 3) -> MatchResult:
    return MatchResult(stage=stage, scale=1, disparity=disparity, entropy=np.zeros_like(disparity),
                       max_disparity=256.0, bin_spacing=1.0, compute_time_s=0.0, latency_s=0.0)


def test_merging_replaces_the_regions_pixels_and_nothing_else():
    """Bug caught: pasting the crop's region at the crop's origin rather than the region's place."""
    answer = _result(np.full((100, 200), 5.0, np.float32))
    region = Region(x=120, y=30, width=20, height=10)
    crop = crop_for(region, image_size=(100, 200), search_range=64, margin=8)
    crop_disparity = np.full(crop.size, 1.0, np.float32)
    rows, columns = crop.region.pixels
    crop_disparity[rows, columns] = 42.0
    refined = RefinedRegion(region, crop, 64.0, _result(crop_disparity))
    merged = merge(answer, [refined])
    assert (merged.disparity[30:40, 120:140] == 42).all()
    outside = np.ones((100, 200), bool)
    outside[30:40, 120:140] = False
    assert (merged.disparity[outside] == 5).all() and (answer.disparity == 5).all()  # the answer untouched
    alone = regions_only(answer, [refined])
    assert (alone.disparity[30:40, 120:140] == 42).all() and np.isinf(alone.disparity[outside]).all()
    assert bounding_box([region, Region(x=10, y=80, width=5, height=5)]) == Region(x=10, y=30, width=130, height=55)


# --- the anytime rule for regions ----------------------------------------------------------------
def _stages(clock: FakeClock, durations: list[float], started: list[int]):
    for stage, duration in enumerate(durations, 1):
        started.append(stage)
        clock.now += duration
        yield Stage(stage)


def _task(clock, name, durations, started, workload=None):
    return RegionTask(item=name, workload=workload or name, stages=lambda: _stages(clock, durations, started))


def _estimator(clock, **knobs):
    return StageCostEstimator(settings=AnytimeSettings(warmup_samples=0, **knobs), clock=clock)


def test_a_region_that_does_not_fit_whole_is_skipped_and_the_next_tried():
    """Bug caught: starting a region whose later stages cannot fit (the first stage's cost alone
    compared with the time left), which publishes the answer late."""
    clock = FakeClock()
    estimator = _estimator(clock)
    started: list[int] = []
    big, small = [0.010, 0.020, 0.040], [0.002, 0.004, 0.008]
    for name, durations in (("big", big), ("small", small)):  # measured once, no deadline
        refine_in_time([_task(clock, name, durations, started)], estimator=estimator, deadline_s=None, last_stage=3,
                       clock=clock)
    started.clear()
    outcome = refine_in_time([_task(clock, "big", big, started), _task(clock, "small", small, started)],
                             estimator=estimator, deadline_s=clock.now + 0.050, last_stage=3, clock=clock)
    assert [item for item, _ in outcome.refined] == ["small"] and outcome.skipped == ("big",)
    assert started == [1, 2, 3]  # the big region never began
    assert clock.now == pytest.approx(0.070 + 0.014 + 0.014)  # the two measuring runs, then the small one only


def test_a_region_that_turns_out_slow_stops_before_a_stage_that_would_end_late():
    clock = FakeClock()
    estimator = _estimator(clock)
    started: list[int] = []
    refine_in_time([_task(clock, "car", [0.01, 0.01, 0.01], started)], estimator=estimator, deadline_s=None,
                   last_stage=3, clock=clock)
    started.clear()
    deadline_s = clock.now + 0.040
    outcome = refine_in_time([_task(clock, "car", [0.03, 0.01, 0.01], started)], estimator=estimator,
                             deadline_s=deadline_s, last_stage=3, clock=clock)
    assert outcome.skipped == ("car",) and started == [1]
    assert clock.now <= deadline_s


def test_a_region_never_measured_runs_only_where_its_prior_fits():
    """With no measurement and no arithmetic there is no prior: under a deadline it is skipped,
    without one it runs and is measured."""
    clock = FakeClock()
    estimator = _estimator(clock)
    started: list[int] = []
    outcome = refine_in_time([_task(clock, "new", [0.01] * 3, started)], estimator=estimator,
                             deadline_s=clock.now + 10, last_stage=3, clock=clock)
    assert outcome.skipped == ("new",) and started == []
    outcome = refine_in_time([_task(clock, "new", [0.01] * 3, started)], estimator=estimator, deadline_s=None,
                             last_stage=3, clock=clock)
    assert [item for item, _ in outcome.refined] == ["new"]
    assert reserve_s(estimator, ["new", "unknown"], last_stage=3) == pytest.approx(0.03)


class _Regions:
    """A Refinement: the regions' predicted time reserved, then refined in time."""

    def __init__(self, clock, estimator, tasks):
        self.clock, self.estimator, self.tasks, self.outcome = clock, estimator, tasks, None

    def reserve_s(self):
        return reserve_s(self.estimator, [task.workload for task in self.tasks], last_stage=3)

    def refine(self, answer, *, deadline_s, finish_s):
        self.outcome = refine_in_time(self.tasks, estimator=self.estimator, deadline_s=deadline_s, last_stage=3,
                                      finish_s=finish_s, clock=self.clock)
        return answer


def test_the_whole_frame_leaves_the_regions_their_predicted_time():
    """Bug caught: planning the whole frame in the full budget, which leaves no region any time
    (the frame's stage 3 takes the budget, every region is skipped)."""
    clock = FakeClock()
    estimator = _estimator(clock)
    controller = AnytimeController(estimator, clock=clock)
    frame = {1: 0.010, 2: 0.020, 3: 0.050}
    region = [0.005, 0.005, 0.010]

    def frame_stages(scale, last):
        return _stages(clock, [frame[stage] for stage in range(1, last + 1)], [])

    started: list[int] = []
    for _ in range(2):  # everything measured, no deadline
        regions = _Regions(clock, estimator, [_task(clock, "car", region, started)])
        controller.run_frame(frame_stages, workload=lambda scale: "frame", scale=1.0, deadline_s=None, max_stage=3,
                             publisher=Publisher(clock), refinement=regions)
    deadline_s = clock.now + 0.085  # the whole frame (0.080) fits, but not with the region (0.020)
    regions = _Regions(clock, estimator, [_task(clock, "car", region, started)])
    record = controller.run_frame(frame_stages, workload=lambda scale: "frame", scale=1.0, deadline_s=deadline_s,
                                  max_stage=3, publisher=Publisher(clock), refinement=regions)
    assert record.reserved_s == pytest.approx(0.020)
    assert record.answer.stage == 2 and [item for item, _ in regions.outcome.refined] == ["car"]
    assert not record.missed_deadline and record.published_s <= deadline_s


# --- regions from messages (rosbags' classes; rclpy's have the same fields) ----------------------
def _polygon(points, stamp_ns=5):
    types = typestore().types
    point, polygon, stamped = (types[f"geometry_msgs/msg/{name}"] for name in ("Point32", "Polygon", "PolygonStamped"))
    return stamped(header=rosbags_messages().header(stamp_ns, "camera_left"),
                   polygon=polygon(points=[point(x=x, y=y, z=z) for x, y, z in points]))


def test_a_region_list_is_box_corners_in_pairs_with_an_optional_range():
    """Bug caught: reading the second corner as a width and height (a box 10 px wide at x 100
    would become 110 px wide)."""
    stamp_ns, regions = regions_from_polygon(_polygon([(100, 20, 48), (110, 50, 0), (-5, 0, 0), (20, 10, 0)]))
    assert stamp_ns == 5
    assert regions == [Region(x=100, y=20, width=10, height=30, max_disparity=48.0),
                       Region(x=0, y=0, width=20, height=10)]
    assert regions_from_polygon(_polygon([])) == (5, [])
    with pytest.raises(InputError, match="corners in pairs, got 3 points"):
        regions_from_polygon(_polygon([(0, 0, 0), (5, 5, 0), (1, 1, 0)]))
    with pytest.raises(InputError, match=r"region 0 from \(5, 5\) to \(5, 9\) has no area"):
        regions_from_polygon(_polygon([(5, 5, 0), (5, 9, 0)]))
    built = rosbags_messages().region_list(regions, rosbags_messages().header(9, "camera_left"))
    assert regions_from_polygon(built) == (9, regions)  # the writer is the reader's inverse
    roi = _roi(x=3, y=4, width=30, height=20)
    assert region_from_roi(roi) == [Region(x=3, y=4, width=30, height=20)]
    assert region_from_roi(_roi(x=0, y=0, width=0, height=0)) == []  # the "full image" value


def _roi(*, x, y, width, height):
    roi = rosbags_messages().region_of_interest(width=width, height=height)
    roi.x_offset, roi.y_offset = x, y
    return roi


# --- the benchmark's scenes ----------------------------------------------------------------------
def test_a_surface_box_is_where_the_camera_sees_it():
    """Bug caught: projecting the boxes without the principal point (every region beside its vehicle)."""
    from hsm_ros.datasets.synthetic import Scene, Surface

    board = Surface(origin=np.array([0.0, 0.0, 50.0]), axis_u=np.array([1.0, 0, 0]), axis_v=np.array([0, 1.0, 0]),
                    texture="camera.png", texel_m=0.01, extent=(1.0, 0.5))
    [(x0, y0, x1, y1, depth_m)] = Scene([board]).boxes(width=641, height=361, focal_length=500.0, z=10.0)
    assert (x0, y0, x1, y1, depth_m) == pytest.approx((320 - 12.5, 180 - 6.25, 320 + 12.5, 180 + 6.25, 40.0))


def test_each_far_vehicle_region_shows_far_pixels():
    from hsm_ros.bench.regions import far_vehicle_frames
    from hsm_ros.datasets.synthetic import FAR_M, MIN_VISIBLE

    [case] = far_vehicle_frames(size=(640, 360), max_disparity=128, count=1)
    frame = case.frame
    depth = frame.focal_length * frame.baseline / frame.ground_truth
    assert case.regions
    for region in case.regions:
        assert region.x + region.width <= 640 and region.y + region.height <= 360
        inside = depth[region.pixels]
        far = (inside >= FAR_M[0] - 5) & (inside < FAR_M[1] + 5)
        assert far.mean() >= MIN_VISIBLE, f"{region}: {far.mean():.2f} of its pixels are far"
