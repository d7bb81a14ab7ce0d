from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hsm_ros"
# Capped so that a CPU machine never resolves to a newer multi-GB CUDA build; install the torch
# build you want first (e.g. CUDA on a GPU machine) and pip keeps it.
TORCH = "torch>=2.1,<=2.13.0"
#: What the tools around the torch network need beside it: the synthetic worlds (scikit-image's
#: photographs texture the scenes; trimesh's meshes ray cast by Embree, whose wheels exist for
#: x86_64 only) and the figures.
AROUND_TORCH = ["scikit-image", "trimesh", 'embreex; platform_machine == "x86_64"', "matplotlib"]

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Anytime HSM stereo depth for ROS 2: per-stage disparity within a deadline",
    license="MIT",
    python_requires=">=3.10",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["py.typed", "weights/*.pt", "weights/*.accuracy.json", "ros/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml", "LICENSE"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=[
        "numpy",
        "opencv-python-headless",
        "tqdm",
        "rosbags",
        "mcap",
    ],
    # torch is an extra so that an installation for the exported stages alone ([runtime]) has none.
    extras_require={
        # The network in PyTorch and the tools around it: the default backend (fast), training,
        # evaluation, benchmarks, synthetic bags (hsm_make_bag), export.
        "torch": [TORCH, *AROUND_TORCH],
        # ruff and mypy: the static checks of .ci/run (ruff.toml, setup.cfg's [mypy]); types-tqdm: tqdm's stubs.
        # ray: the cluster extra's engine, which the tests run on a local instance.
        "test": [TORCH, *AROUND_TORCH, "pytest", "pyyaml", "mcap-ros2-support", "ruff>=0.17", "mypy>=2.4", "types-tqdm", "ray>=2.40",
                 "onnx>=1.17", "onnxscript>=0.5", "onnxruntime>=1.20", "openvino>=2024.4"],
        # hsm_process --ray: one task per bag on a Ray cluster.
        "cluster": [TORCH, *AROUND_TORCH, "ray>=2.40"],
        # hsm_export: the stages as ONNX graphs (torch's exporter writes them with onnxscript).
        "export": [TORCH, *AROUND_TORCH, "onnx>=1.17", "onnxscript>=0.5"],
        # backend onnxruntime: the exported stages in ONNX Runtime (onnx reads their metadata);
        # without the torch extra, hsm_node and hsm_disparity run them and nothing else needs torch.
        "runtime": ["onnxruntime>=1.20", "onnx>=1.17"],
        # backend openvino: the exported stages in OpenVINO.
        "openvino": ["openvino>=2024.4", "onnx>=1.17"],
        # A ROS installation already provides these; the PyPI wheels are for a ROS-less venv.
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces", "foxglove-sdk>=0.30.3,<0.31"],
    },
    entry_points={
        "console_scripts": [
            "hsm_disparity = hsm_ros.cli.disparity:main",
            "hsm_node = hsm_ros.cli.node:main",
            "hsm_lifecycle_node = hsm_ros.cli.node:lifecycle_main",
            "hsm_bench = hsm_ros.cli.bench:main",
            "hsm_make_bag = hsm_ros.cli.make_bag:main",
            "hsm_replay = hsm_ros.cli.replay:main",
            "hsm_eval = hsm_ros.cli.evaluate:main",
            "hsm_process = hsm_ros.cli.process:main",
            "hsm_export = hsm_ros.cli.export:main",
            "hsm_train = hsm_ros.cli.train:main",
            "hsm_bag_to_folder = hsm_ros.cli.bag_to_folder:main",
            "hsm_ctl = hsm_ros.cli.ctl:main",
            "hsm_view = hsm_ros.cli.view:main",
        ],
    },
)
