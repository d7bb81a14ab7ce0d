"""The record of a processing run's output directory: which depth bags are finished, under which
settings, with what outcome. ``OUT/manifest.json``, rewritten atomically (a temporary file moved
into place) after every bag, so that an interrupted run leaves it as it was after the last bag
that finished."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from .bag import BagOutcome
from .settings import ProcessSettings

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1


class Manifest:
    """``OUT/manifest.json``: ``{"version", "bags": {output name: outcome + "fingerprint" +
    "settings"}}``. A bag counts as done (:meth:`done`) when its entry has no error, was made
    under settings of the same fingerprint, and its output exists."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out / MANIFEST_NAME
        self.bags: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            try:
                content = json.loads(self.path.read_text())
                if content.get("version") != MANIFEST_VERSION or not isinstance(content.get("bags"), dict):
                    raise ValueError(f"version {content.get('version')!r}, expected {MANIFEST_VERSION}")
            except (OSError, ValueError, AttributeError) as error:
                raise ValueError(f"{self.path} is not an hsm_process manifest: {error}") from error
            self.bags = content["bags"]

    def done(self, name: str, settings: ProcessSettings) -> bool:
        """Whether the depth bag ``name`` is finished under ``settings``' outputs."""
        entry = self.bags.get(name)
        return (entry is not None and entry.get("error") is None and entry.get("fingerprint") == settings.fingerprint()
                and (self.out / name).exists())

    def outcome(self, name: str) -> BagOutcome:
        """The recorded outcome of ``name``."""
        entry = {key: value for key, value in self.bags[name].items() if key not in ("fingerprint", "settings")}
        return BagOutcome.from_dict(entry)

    def record(self, name: str, outcome: BagOutcome, settings: ProcessSettings) -> None:
        """Enter ``outcome`` for ``name`` and rewrite the file atomically."""
        self.bags[name] = {**outcome.as_dict(), "fingerprint": settings.fingerprint(), "settings": settings.outputs()}
        self.write()

    def write(self) -> None:
        """(Re)write the file atomically: a run's manifest exists from its start on."""
        self.out.mkdir(parents=True, exist_ok=True)
        descriptor, staging = tempfile.mkstemp(prefix=f".{MANIFEST_NAME}.", dir=self.out)
        try:
            with os.fdopen(descriptor, "w") as stream:
                json.dump({"version": MANIFEST_VERSION, "bags": self.bags}, stream, indent=2, sort_keys=True)
                stream.write("\n")
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(staging, 0o666 & ~umask)  # mkstemp makes it private; the manifest is read like the bags
            os.replace(staging, self.path)
        except BaseException:
            Path(staging).unlink(missing_ok=True)
            raise
