# hsm_node parameters, every one with its default.
# Use: ros2 run hsm_ros hsm_node --ros-args --params-file config/hsm.yaml
# (installed copy: share/hsm_ros/config/hsm.yaml). Doubles must be written with a decimal point.
# Runtime changes (ros2 param set) take effect on the next frame; read-only ones need a restart.
hsm_node:
  ros__parameters:
    # deadline_ms: Latency budget per frame in ms; 0 = no deadline. A stage predicted to end
    #   after it is not started; stage 1 always runs. (range [0.0, 60000.0])
    deadline_ms: 0.0
    # deadline_reference: Where the budget starts: 'arrival' (when the pair is complete at the
    #   node) or 'stamp' (the images' header stamp, on the node's clock). (one of arrival,
    #   stamp)
    deadline_reference: "arrival"
    # max_disparity: Search range in input pixels (rounded up as the published code does:
    #   scaled, to a multiple of 64, at least 128). (range [1, 4096])
    max_disparity: 256
    # input_scale: Scale the images by this before matching (paper: 1 = F, 0.5 = H, 0.25 = Q);
    #   disparities are always published at full resolution. (range [0.05, 1.0])
    input_scale: 1.0
    # max_stage: Finest stage to compute: 1 (1/32 volume), 2 (1/16) or 3 (1/8). (range [1, 3])
    max_stage: 3
    # entropy_threshold: Pixels whose disparity distribution has a higher entropy (nats) are
    #   published as invalid; negative = keep every pixel. (range [-1.0, 10.0])
    entropy_threshold: -1.0
    # device: Torch device: 'cpu', 'cuda' or 'cuda:N'. Changing it at runtime reloads the
    #   network on the new device before the next frame, or is refused with the reason.
    device: "cpu"
    # weights: Checkpoint file (published HSM .tar or hsm_train output); empty = the weights
    #   shipped with hsm_ros. A runtime change is loaded and checked first, then used from the
    #   next frame; a file that does not load is refused with the reason.
    weights: ""
    # half_precision: float16 inference (CUDA only).
    half_precision: false
    # backend: How the network runs: 'fast' (batch norm folded, oneDNN 3D convolutions,
    #   channels-last on the CPU; same results within float32 rounding) or 'eager' (as
    #   trained). (one of fast, eager)
    backend: "fast"
    # approximate_sync: Pair left and right images by nearest stamp within sync_tolerance_s
    #   instead of by identical stamps.
    approximate_sync: false
    # sync_tolerance_s: Largest stamp difference for approximate pairing, seconds. (range
    #   [0.0, 1.0])
    sync_tolerance_s: 0.005
    # queue_size: Unpaired images kept per side while waiting for the other side; also the
    #   depth of the subscriptions. (range [1, 100])
    queue_size: 5
    # input_qos: Reliability of the subscriptions ('best_effort' receives from both kinds of
    #   publisher). (one of best_effort, reliable; read-only)
    input_qos: "best_effort"
    # output_qos: Reliability of the publishers. (one of best_effort, reliable; read-only)
    output_qos: "reliable"
    # publish_stages: Publish disparity/stage_<k> as each stage finishes.
    publish_stages: true
    # publish_confidence: Publish confidence/stage_<k> (32FC1, 1 - entropy/log(bins)).
    publish_confidence: false
    # publish_depth: Publish depth (32FC1, metres, NaN = invalid) for the final stage.
    publish_depth: false
    # max_image_pixels: Larger images are rejected (bounds memory and time). (range [1,
    #   100000000])
    max_image_pixels: 12000000
