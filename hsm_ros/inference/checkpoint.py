"""Loading and saving HSMNet weights: published checkpoints and the project's own format.

Published checkpoints (``final-768px.tar``, ``kitti.tar``) are dicts with a ``state_dict``
whose keys carry ``torch.nn.DataParallel``'s ``module.`` prefix and the published module
names; :data:`_PUBLISHED_RULES` is the one place that maps those names to ours. The project's
own format is a dict ``{"format": FORMAT, "version": VERSION, "state_dict": ..., "metadata": ...}``
with our names. Every load uses ``torch.load(..., weights_only=True)`` and checks every key and
shape: a file that is not what it claims is a :class:`CheckpointError`, never a partial load.

:class:`Weights` is one set of weights with everything that belongs to them: the file, the search
ranges they were validated at, their accuracy table and the input normalisation they expect.
"""

from __future__ import annotations

import functools
import os
import pickle
import re
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..anytime.calibration import AccuracyTable, file_sha256, find_table, table_path

if TYPE_CHECKING:  # torch is imported where weights are read or built: the module's errors and
    import torch  # Normalisation serve the exported backends of an installation without torch

    from ..model import HSMNet

FORMAT = "hsm_ros.checkpoint"  # the format's name as every checkpoint file records it (not a module path)
VERSION = 1


#: Where the package keeps its shipped default weights.
DEFAULT_WEIGHTS = Path(__file__).parents[1] / "weights" / "hsm_ros_default.pt"


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, foreign or does not fit the network."""


def default_weights_path() -> Path:
    """The shipped weights file; a clear error where the installation lacks it."""
    if not DEFAULT_WEIGHTS.is_file():
        raise FileNotFoundError(
            f"the shipped weights {DEFAULT_WEIGHTS} are missing from this installation: reinstall hsm_ros, or pass"
            " a checkpoint (a published HSM .tar or an hsm_train checkpoint) as weights"
        )
    return DEFAULT_WEIGHTS


# Published unit names -> ours. Each rule matches the module path of one conv(+BN) unit; the
# unit's own children (published ``0``/``1``, ``cbr_unit.0``/``cbr_unit.1`` or
# ``conv1``/``bn``) become our ``conv``/``bn``.
_RESIDUAL_INDEX = {"3": 0, "5": 1, "6": 2, "7": 3}  # res_block3, 5, 6, 7 -> residual_blocks.0-3
_UP_INDEX = {"6": 0, "5": 1, "4": 2}  # upconv6, 5, 4 and iconv5, 4, 3 -> up_convs / fuse_convs
_FUSE_INDEX = {"5": 0, "4": 1, "3": 2}
_LEVEL_INDEX = {"6": 0, "5": 1, "4": 2, "3": 3}  # decoder6 (1/64) ... decoder3 (1/8), proj6 ... proj3
_PUBLISHED_RULES: list[tuple[str, Callable[[re.Match[str]], str]]] = [
    (r"feature_extraction\.convbnrelu1_([123])\.cbr_unit", lambda m: f"encoder.stem.{int(m[1]) - 1}"),
    (r"feature_extraction\.res_block([3567])\.0\.convbnrelu1\.cbr_unit",
     lambda m: f"encoder.residual_blocks.{_RESIDUAL_INDEX[m[1]]}.conv1"),
    (r"feature_extraction\.res_block([3567])\.0\.convbn2\.cb_unit",
     lambda m: f"encoder.residual_blocks.{_RESIDUAL_INDEX[m[1]]}.conv2"),
    (r"feature_extraction\.res_block([3567])\.0\.downsample",
     lambda m: f"encoder.residual_blocks.{_RESIDUAL_INDEX[m[1]]}.shortcut"),
    (r"feature_extraction\.pyramid_pooling\.path_module_list\.([0-3])\.cbr_unit",
     lambda m: f"encoder.spatial_pyramid_pooling.branches.{m[1]}"),
    (r"feature_extraction\.upconv([654])\.1\.cbr_unit", lambda m: f"encoder.up_convs.{_UP_INDEX[m[1]]}.conv"),
    (r"feature_extraction\.iconv([543])\.cbr_unit", lambda m: f"encoder.fuse_convs.{_FUSE_INDEX[m[1]]}"),
    (r"feature_extraction\.proj([6543])\.cbr_unit", lambda m: f"encoder.projections.{_LEVEL_INDEX[m[1]]}"),
    (r"decoder([6543])\.convs\.(\d)\.(conv[12])", lambda m: f"decoders.{_LEVEL_INDEX[m[1]]}.blocks.{m[2]}.{m[3]}"),
    (r"decoder([6543])\.convs\.(\d)\.downsample",
     lambda m: f"decoders.{_LEVEL_INDEX[m[1]]}.blocks.{m[2]}.shortcut"),
    (r"decoder([6543])\.pool_convs\.([0-3])", lambda m: f"decoders.{_LEVEL_INDEX[m[1]]}.pyramid_pooling.branches.{m[2]}"),
    (r"decoder([6543])\.classify\.0", lambda m: f"decoders.{_LEVEL_INDEX[m[1]]}.cost_head.hidden"),
    (r"decoder([6543])\.up\.1", lambda m: f"decoders.{_LEVEL_INDEX[m[1]]}.upsampler.conv"),
]
_UNIT_CHILD = {"0": "conv", "1": "bn", "conv1": "conv", "bn": "bn"}
_UNIT_KEY = re.compile(r"(?P<unit>.+)\.(?P<child>0|1|conv1|bn)\.(?P<parameter>\w+)")
_COMPILED_RULES = [(re.compile(pattern), rename) for pattern, rename in _PUBLISHED_RULES]
# The final cost convolution has a bias and no batch norm: a bare Conv3d on both sides.
_COST_OUTPUT = re.compile(r"decoder([6543])\.classify\.2\.0\.(weight|bias)")
# Disparity-regression buffers: a function of max_disparity, not learned; some training
# snapshots carry them, and the published loader drops them too.
_REGRESSION_BUFFER = re.compile(r"disp_reg\d+\.disp")


def published_to_own_key(key: str) -> str | None:
    """Our name for a published ``state_dict`` key (``module.`` prefix optional); None if foreign."""
    key = key.removeprefix("module.")
    cost_output = _COST_OUTPUT.fullmatch(key)
    if cost_output:
        return f"decoders.{_LEVEL_INDEX[cost_output[1]]}.cost_head.output.{cost_output[2]}"
    unit_key = _UNIT_KEY.fullmatch(key)
    if unit_key is None:
        return None
    for pattern, rename in _COMPILED_RULES:
        unit = pattern.fullmatch(unit_key["unit"])
        if unit:
            return f"{rename(unit)}.{_UNIT_CHILD[unit_key['child']]}.{unit_key['parameter']}"
    return None


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a published or own checkpoint: ``(state_dict with our key names, metadata)``.

    The metadata of a published checkpoint is ``{"source": "published", "epoch": ...}``. Raises
    :class:`CheckpointError` naming the file for anything that is not a readable checkpoint.
    """
    path = Path(path)
    return _weights(path, _read(path))


def _read(path: Path) -> Mapping[str, Any]:
    """The checkpoint file's content, loaded weights-only; CheckpointError for anything else."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    import torch

    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        # torch's own message is long and suggests weights_only=False, which we never do.
        _, _, detail = str(error).partition("WeightsUnpickler error:")
        detail = (detail.strip().splitlines() or ["unsupported content"])[0]
        raise CheckpointError(
            f"{path}: not a readable checkpoint (refused by the weights-only loader: {detail})"
        ) from error
    except Exception as error:  # torch raises many types for truncated or foreign files
        detail = (str(error).strip().splitlines() or [""])[0]
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(error).__name__}: {detail})") from error
    if not isinstance(content, Mapping) or not isinstance(content.get("state_dict"), Mapping):
        found = sorted(map(str, content))[:5] if isinstance(content, Mapping) else type(content).__name__
        raise CheckpointError(f"{path}: not an HSM checkpoint (no 'state_dict'; found {found})")
    for key, value in content["state_dict"].items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: entry '{key}' is a {type(value).__name__}, not a tensor")
    return content


def _weights(path: Path, content: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(state_dict with our key names, metadata)`` of a checkpoint's content."""
    if content.get("format") == FORMAT:
        if content.get("version") != VERSION:
            raise CheckpointError(f"{path}: {FORMAT} version {content.get('version')!r}, this code reads {VERSION}")
        return dict(content["state_dict"]), dict(content.get("metadata", {}))
    state_dict = {}
    for key, value in content["state_dict"].items():
        if _REGRESSION_BUFFER.search(key):
            continue
        own_key = published_to_own_key(key)
        if own_key is None:
            raise CheckpointError(f"{path}: unexpected key '{key}' (not part of the published HSM network)")
        state_dict[own_key] = value
    return state_dict, {"source": "published", "epoch": content.get("epoch")}


def load_training_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``training_state`` of an own checkpoint written by ``save_checkpoint``."""
    return load_resumable(path)[2]


def load_resumable(path: str | os.PathLike[str]
                   ) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """``(state_dict, metadata, training_state)`` of a run's checkpoint, from one read of the file,
    with every check of :func:`load_checkpoint`."""
    path = Path(path)
    content = _read(path)
    state_dict, metadata = _weights(path, content)
    if "training_state" not in content:
        raise CheckpointError(f"{path}: holds weights but no training state to resume from")
    return state_dict, metadata, dict(content["training_state"])


def load_network(
    path: str | os.PathLike[str], *, device: str | torch.device = "cpu"
) -> tuple[HSMNet, dict[str, Any]]:
    """Build an :class:`HSMNet` in eval mode from a checkpoint file: ``(network, metadata)``."""
    weights = Weights.load(path)
    return weights.network(device=device), dict(weights.metadata)


@functools.cache
def _expected_shapes() -> dict[str, tuple[int, ...]]:
    """Every key of :class:`HSMNet`'s state dict and its shape (built on the meta device: no
    memory, no draw from the random number generator)."""
    import torch

    from ..model import HSMNet

    with torch.device("meta"):
        return {key: tuple(tensor.shape) for key, tensor in HSMNet().state_dict().items()}


def check_state_dict(state_dict: Mapping[str, torch.Tensor], *, source: str) -> None:
    """Raise :class:`CheckpointError` at the first missing, extra or mis-shaped key."""
    expected = _expected_shapes()
    for key, shape in expected.items():
        if key not in state_dict:
            raise CheckpointError(f"{source}: missing key '{key}'")
        if tuple(state_dict[key].shape) != shape:
            raise CheckpointError(
                f"{source}: key '{key}' has shape {tuple(state_dict[key].shape)}, the network expects {shape}"
            )
    for key in state_dict:
        if key not in expected:
            raise CheckpointError(f"{source}: unexpected key '{key}'")


def validated_search_ranges(metadata: Mapping[str, Any]) -> tuple[int, ...] | None:
    """The network search ranges (px) a checkpoint's weights are known to work at: the ranges its
    accuracy matrix validated, else the ranges it was trained at; None where it says neither
    (e.g. a published checkpoint)."""
    for key in ("validated_search_ranges", "search_ranges"):
        if metadata.get(key):
            return tuple(sorted(int(value) for value in metadata[key]))
    # hsm_train checkpoints from before search ranges were drawn per batch name one range.
    if isinstance(metadata.get("max_disparity"), int) and "iterations" in metadata:
        return (metadata["max_disparity"],)
    return None


@dataclass(frozen=True)
class Normalisation:
    """The per-channel RGB ``mean`` and ``std`` (of values in [0, 1]) that weights expect their
    input normalised by."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """uint8/float RGB ``(H, W, 3)`` in [0, 255] -> normalised ``(3, H, W)`` float32."""
        mean, std = np.array(self.mean, np.float32), np.array(self.std, np.float32)
        scaled = (np.asarray(image, np.float32) / 255.0 - mean) / std
        return np.ascontiguousarray(scaled.transpose(2, 0, 1))


#: ImageNet's statistics: what the published weights and the package's own were trained with.
IMAGENET = Normalisation(mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))


@dataclass(frozen=True, kw_only=True, eq=False)
class Weights:
    """One set of HSMNet weights and what belongs to them.

    ``path`` is the checkpoint file (None for weights made in memory, e.g. :meth:`random`);
    ``state_dict`` has our key names, every key and shape checked; ``metadata`` is what the
    checkpoint says about itself; ``normalisation`` is the input normalisation the weights expect.
    Read with :meth:`load`; build networks with :meth:`network`.
    """

    path: Path | None
    state_dict: Mapping[str, torch.Tensor]
    metadata: Mapping[str, Any]
    normalisation: Normalisation = IMAGENET

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> Weights:
        """The weights in the checkpoint at ``path`` (None = the shipped ones, see
        :func:`default_weights_path`); :class:`CheckpointError` naming the file for anything that
        is not a readable checkpoint of this network."""
        path = default_weights_path() if path is None else Path(path)
        state_dict, metadata = load_checkpoint(path)
        check_state_dict(state_dict, source=str(path))
        return cls(path=path, state_dict=state_dict, metadata=metadata)

    @classmethod
    def of_network(cls, network: HSMNet, metadata: Mapping[str, Any] | None = None) -> Weights:
        """``network``'s current weights (shared, not copied) with its checkpoint's ``metadata``,
        if known; no file."""
        return cls(path=None, state_dict=network.state_dict(), metadata=dict(metadata or {}))

    @classmethod
    def random(cls, *, seed: int = 0) -> Weights:
        """An untrained network's weights, the same for the same ``seed`` (the global random
        number generator is left as it was): exercises a pipeline, its disparities mean nothing."""
        import torch

        from ..model import HSMNet

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return cls.of_network(HSMNet())

    def network(self, *, device: str | torch.device = "cpu") -> HSMNet:
        """A new :class:`HSMNet` with these weights, in eval mode on ``device``: the caller's to
        move, cast or train."""
        from ..model import HSMNet

        network = HSMNet()
        network.load_state_dict(self.state_dict, strict=True)
        return network.to(device).eval()

    @property
    def validated_ranges(self) -> tuple[int, ...] | None:
        """The network search ranges (px) these weights are known to work at, or None (see
        :func:`validated_search_ranges`)."""
        return validated_search_ranges(self.metadata)

    @property
    def table_path(self) -> Path | None:
        """Where the accuracy table of these weights lives (it may not exist); None without a file."""
        return None if self.path is None else table_path(self.path)

    @functools.cached_property
    def accuracy_table(self) -> AccuracyTable | None:
        """The accuracy table beside the file, read on first use; None where there is none (or no
        file); :class:`~hsm_ros.anytime.calibration.AccuracyTableError` if the file there is broken
        or was measured for other weights."""
        return None if self.path is None else find_table(self.path)

    @functools.cached_property
    def sha256(self) -> str | None:
        """The SHA-256 of the file (what an accuracy table names), None without a file."""
        return None if self.path is None else file_sha256(self.path)


def save_checkpoint(path: str | os.PathLike[str], network: HSMNet, *, metadata: Mapping[str, Any],
                    training_state: Mapping[str, Any] | None = None) -> None:
    """Write ``network``'s weights in the project format, atomically (never a half-written file).

    ``metadata`` (what it was trained on, iterations, metrics, ...) must hold only plain
    Python values (str, int, float, bool, None, lists and dicts of them). ``training_state``
    (optimizer state, step, history) lets training resume; loaders of weights ignore it.
    """
    import torch

    path = Path(path)
    content = {
        "format": FORMAT,
        "version": VERSION,
        "state_dict": {key: value.detach().cpu() for key, value in network.state_dict().items()},
        "metadata": dict(metadata),
    }
    if training_state is not None:
        content["training_state"] = dict(training_state)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(descriptor)
    try:
        torch.save(content, temporary)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
