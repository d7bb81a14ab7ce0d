"""The exported backends' start-up cache: what ONNX Runtime and OpenVINO make of a stage graph when
they load it (ONNX Runtime's optimised graph, OpenVINO's compiled model), kept on disk so that a
second start of the same graph loads that instead of making it again.

Every graph has its own entry, a directory ``<root>/<runtime>-<version>/<cpu>/<sha256>/``: the
runtime and its version, the CPU (architecture, model and flags: ONNX Runtime's optimised graph
holds memory layouts for this CPU's vector width) and the SHA-256 of the graph file's bytes. A
changed graph, another runtime version or another kind of CPU therefore never meets an entry made
for another one. The root is ``$XDG_CACHE_HOME/hsm_ros`` (default ``~/.cache/hsm_ros``); entries
are never removed (``rm -r`` the root to reclaim the space). Where an entry cannot be created or
written, the stages load without the cache and one line is logged per process and root.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import re
import secrets
import tempfile
from functools import cache
from pathlib import Path

from ..anytime.calibration import file_sha256
from .precision import cpu_flags, cpu_model

LOG = logging.getLogger(__name__)
#: The roots already said to be unusable in this process (one line each).
_UNUSABLE: set[Path] = set()


def cache_root() -> Path:
    """Where the entries live: ``$XDG_CACHE_HOME/hsm_ros``, else ``~/.cache/hsm_ros``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hsm_ros"


@cache
def cpu_key() -> str:
    """A short hash of this CPU's architecture, model and flags (what decides the kernels and
    memory layouts a runtime picks)."""
    text = "\n".join((platform.machine(), cpu_model(), " ".join(sorted(cpu_flags()))))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def entry_directory(graph: Path, *, runtime: str, version: str) -> Path | None:
    """The entry of stage graph ``graph`` for ``runtime`` at ``version``, created if new; None
    (with one logged line per process and root) where it cannot be created or written."""
    root = cache_root()
    safe_version = re.sub(r"[^A-Za-z0-9._-]+", "_", version)
    directory = root / f"{runtime}-{safe_version}" / cpu_key() / file_sha256(graph)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as error:
        if root not in _UNUSABLE:
            _UNUSABLE.add(root)
            LOG.warning("hsm_ros: the exported stages load without a start-up cache (each start compiles them "
                        "again): cannot write %s: %s", directory, error)
        return None
    return directory


def staging_path(final: Path) -> Path:
    """A name beside ``final`` to write it under before :func:`publish` moves it into place (the
    same suffix: a runtime may choose the format by it), unique to this process and call."""
    return final.with_name(f".{final.stem}.{os.getpid()}.{secrets.token_hex(4)}{final.suffix}")


def publish(staging: Path, final: Path) -> str | None:
    """Move ``staging`` to ``final`` in one step, so that a reader (another worker starting at
    the same time) sees the whole file or none; where that fails, remove ``staging`` and say why
    (None: moved)."""
    try:
        os.replace(staging, final)
    except OSError as error:
        staging.unlink(missing_ok=True)
        return f"not kept: {final} ({error})"
    return None


def keep_text(final: Path, text: str) -> str | None:
    """Write ``text`` to ``final`` in one step (through :func:`staging_path` and :func:`publish`),
    making its folder; None, or why not."""
    staging = staging_path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        staging.write_text(text)
    except OSError as error:
        with contextlib.suppress(OSError):  # its folder may be what could not be made
            staging.unlink(missing_ok=True)
        return f"cannot write {final}: {error}"
    return publish(staging, final)
