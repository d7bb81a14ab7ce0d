# hsm_node parameters, every one with its default.
# Use: ros2 run hsm_ros hsm_node --ros-args --params-file config/hsm.yaml
# (installed copy: share/hsm_ros/config/hsm.yaml). '/**' applies to any node name and namespace.
# Runtime changes (ros2 param set) take effect on the next frame; read-only ones need a restart.
# QoS: the standard read-only qos_overrides.<topic>.<publisher|subscription>.<policy> parameters,
# e.g. qos_overrides./left/image_rect.subscription.reliability: reliable (topics fully qualified).
# Generated from hsm_ros/serving/settings.py (python -m hsm_ros.serving.settings > config/hsm.yaml).
/**:
  ros__parameters:
    # deadline_ms: Latency budget per frame in ms; 0 = no deadline. A stage predicted to end after
    #   it is not started; stage 1 always runs. (range [0.0, 60000.0])
    deadline_ms: 0.0
    # deadline_reference: Where the budget starts: 'arrival' (when the pair is complete at the node)
    #   or 'stamp' (the images' header stamp, on the node's clock). (one of arrival, stamp)
    deadline_reference: "arrival"
    # max_disparity: Search range in input pixels (rounded up as the published code does: scaled, to
    #   a multiple of 64, at least 128). (range [1, 4096])
    max_disparity: 256
    # input_scale: Scale the images by this before matching (paper: 1 = F, 0.5 = H, 0.25 = Q; up to
    #   2 upsamples them, at 4x the cost: see docs/training.md on when that helps); disparities are
    #   always published at full resolution. (range [0.05, 2.0])
    input_scale: 1.0
    # scale_policy: 'auto': under a deadline, run each frame at the (input scale, last stage) with
    #   the lowest expected error that is predicted to fit, from the weights' accuracy table
    #   (<weights stem>.accuracy.json, made by hsm_bench accuracy --calibrate; shipped for the
    #   default weights) and the measured stage costs, among the table's scales up to input_scale;
    #   without a deadline, or without a table (logged), it runs as 'fixed'. 'fixed': always
    #   input_scale. (one of auto, fixed)
    scale_policy: "auto"
    # max_stage: Finest stage to compute: 1 (1/32 volume), 2 (1/16) or 3 (1/8). (range [1, 3])
    max_stage: 3
    # confidence_threshold: Pixels whose confidence (1 - entropy / log(bins), the same scale for
    #   every stage) is below this are published as invalid; 0 keeps every pixel. (range [0.0, 1.0])
    confidence_threshold: 0.0
    # device: Torch device: 'cpu', 'cuda' or 'cuda:N'. Changing it at runtime reloads the network on
    #   the new device before the next frame, or is refused with the reason.
    device: "cpu"
    # weights: Checkpoint file (published HSM .tar or hsm_train output); empty = the weights shipped
    #   with hsm_ros. A runtime change is loaded and checked first, then used from the next frame; a
    #   file that does not load is refused with the reason.
    weights: ""
    # precision: Network precision: 'auto' (fp16 on CUDA, bf16 on CPUs with native bf16 arithmetic
    #   (AMX, AVX-512 BF16), fp32 elsewhere), 'fp32', 'bf16' or 'fp16' (CUDA only). Softmax,
    #   regression and confidence are computed in float32 in every case. (one of auto, fp32, bf16,
    #   fp16)
    precision: "auto"
    # backend: How the network runs: 'fast' (batch norm folded, oneDNN 3D convolutions, channels-
    #   last on the CPU; same results within float32 rounding), 'eager' (as trained), the stages
    #   hsm_export wrote (the exported parameter) in 'onnxruntime' or 'openvino' (fp32, CPU) or
    #   'tensorrt' (device cuda[:N], fp16 engines; fp32 with precision fp32), or 'auto': on the CPU
    #   the (backend, precision) measured fastest at warmup_size (else the export's camera size)
    #   among the ones that run accurately here, measured once per machine and recorded (logged, and
    #   in /diagnostics' 'backend choice'); on CUDA tensorrt with exported (docs/export.md). (one of
    #   fast, eager, onnxruntime, openvino, tensorrt, auto)
    backend: "fast"
    # exported: The hsm_export directory backends onnxruntime, openvino, tensorrt and auto run
    #   (exported for the camera's image size, max_disparity and input_scale; hsm_export's default
    #   scales serve scale_policy auto); unused by fast and eager (so a runtime switch can set it
    #   first).
    exported: ""
    # warmup_size: WxH: run three frames of this size through the network when the node starts (or
    #   is configured), at every input scale scale_policy may choose, so that the first real frame
    #   does not pay for first-call set-up and is planned on measured stage costs; empty = the costs
    #   are learned between frames at the camera's size (the first frames get what the stage costs
    #   predicted from the network's arithmetic fit).
    warmup_size: ""
    # approximate_sync: Pair left and right images by nearest stamp within sync_tolerance_s instead
    #   of by identical stamps.
    approximate_sync: false
    # sync_tolerance_s: Largest stamp difference for approximate pairing, seconds. (range [0.0,
    #   1.0])
    sync_tolerance_s: 0.005
    # queue_size: Unpaired images kept per side while waiting for the other side, and pairs kept
    #   waiting for camera infos; also the depth of the subscriptions. (range [1, 100])
    queue_size: 5
    # image_transport: Input images: 'raw' (sensor_msgs/Image on <side>/image_rect) or 'compressed'
    #   (sensor_msgs/CompressedImage, jpeg or png, on <side>/image_rect/compressed). (one of raw,
    #   compressed; read-only)
    image_transport: "raw"
    # publish_stages: Publish disparity/stage_<k> as each stage finishes.
    publish_stages: true
    # publish_disparity_image: Publish the final disparity as images for viewers: disparity/image
    #   (32FC1, the DisparityImage's image) and disparity/image_color (rgb8); each only while it has
    #   a subscriber.
    publish_disparity_image: true
    # publish_confidence: Publish confidence (32FC1 in [0, 1], the final stage) and
    #   confidence/stage_<k>; each only while it has a subscriber.
    publish_confidence: true
    # publish_depth: Publish depth (32FC1, metres, NaN = invalid) and depth/camera_info (the left
    #   camera's) for the final stage; only while depth has a subscriber.
    publish_depth: true
    # depth_min_disparity: Smallest disparity (px, after the principal-point offset) that depth,
    #   points2 and points2/stage_<k> turn into a distance: a pixel below it is invalid there (NaN),
    #   as the sky's near-zero disparities are, which would otherwise become finite points millions
    #   of metres away. At 1 px a half-pixel error is half the depth, and the farthest point is f x
    #   baseline (120 m at f = 1000 px, 0.12 m); 0 keeps every positive disparity. disparity itself
    #   keeps every value. (range [0.0, 4096.0])
    depth_min_disparity: 1.0
    # publish_points: Publish points2 (sensor_msgs/PointCloud2 as stereo_image_proc's
    #   point_cloud_node: x, y, z, rgb, left optical frame, NaN = invalid) for the final stage.
    publish_points: false
    # publish_stage_points: Also publish points2/stage_<k> as each stage finishes.
    publish_stage_points: false
    # max_image_pixels: Larger images are rejected (bounds memory and time). (range [1, 100000000])
    max_image_pixels: 12000000
    # roi_valid_s: How long a set of regions (on regions, stamped; or roi, stamped on arrival)
    #   applies to later frames: a frame takes the newest set stamped at or before it and at most
    #   this much older; an older one is stale and ignored (counted). (range [0.0, 60.0])
    roi_valid_s: 0.5
    # roi_scale: Input scale of the regions' refinement: the fine stage on a crop of both views per
    #   region, at this scale whatever scale the whole frame ran at (up to 2 upsamples the crop).
    #   (range [0.25, 2.0])
    roi_scale: 1.0
    # roi_margin: Context around a region in its crop, input px on every side (besides the search
    #   range to its left); benchmarks/results/region_crops.md measures it. (range [0, 256])
    roi_margin: 32
    # roi_order: Which regions come first when not all fit the deadline: 'disparity' (the smallest
    #   search range first: the farthest objects) or 'given' (as listed). (one of disparity, given)
    roi_order: "disparity"
