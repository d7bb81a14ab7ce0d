"""The photographs the synthetic worlds texture their surfaces with.

Always there: 16 scikit-image photographs (never its Middlebury "motorcycle" pair, the accuracy
yardstick). Where one is built (``python scripts/texture_library.py --out DIR``), a **texture
library** adds many more: a folder of RGB JPEG files and an ``index.json`` that lists each with
its source and licence. While a library is in use (:func:`use_texture_library`, ``hsm_train
--textures DIR``), the worlds draw their photographs from its files and the scikit-image set
alike; without one they draw exactly what they drew before (same seeds, same scenes).

A texture is named by a string: a scikit-image file name (``"brick.png"``) or
``"library:RELATIVE/PATH.jpg"`` for a file of the library in use.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

#: scikit-image photographs drawn for objects and backgrounds (file names).
OBJECT_TEXTURES = ("astronaut.png", "chelsea.png", "coffee.png", "rocket.jpg", "camera.png", "coins.png",
                   "page.png", "text.png", "moon.png", "color.png", "hubble_deep_field.jpg", "ihc.png", "horse.png")
ROAD_TEXTURE, WALL_TEXTURE, VERGE_TEXTURE = "gravel.png", "brick.png", "grass.png"
#: The prefix of a texture name that lies in the library in use.
LIBRARY_PREFIX = "library:"
#: The library's list of files, written last by its builder.
LIBRARY_INDEX = "index.json"


class TextureError(ValueError):
    """A texture library that is not one (no index, a listed file missing) or a name that cannot be found."""


@dataclass(frozen=True)
class TextureLibrary:
    """A built library: ``root`` and the ``files`` its index lists (paths relative to it, sorted),
    ``digest`` the SHA-256 of the index (what a rendered pool records)."""

    root: Path
    files: tuple[str, ...]
    digest: str

    @classmethod
    def open(cls, root: str | os.PathLike[str]) -> TextureLibrary:
        """The library at ``root``; a TextureError names a missing index, an empty one or the
        first listed file that is not there."""
        root = Path(root)
        index = root / LIBRARY_INDEX
        try:
            text = index.read_text()
            entries = json.loads(text)["textures"]
            files = tuple(sorted(str(entry["file"]) for entry in entries))
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise TextureError(f"{root} is not a texture library ({index}: {error}); build one with "
                               "python scripts/texture_library.py --out DIR") from None
        if not files:
            raise TextureError(f"{index} lists no texture")
        if missing := next((name for name in files if not (root / name).is_file()), None):
            raise TextureError(f"{index} lists {missing}, which is not in {root}")
        return cls(root=root, files=files, digest=hashlib.sha256(text.encode()).hexdigest())

    def names(self) -> tuple[str, ...]:
        return tuple(LIBRARY_PREFIX + name for name in self.files)


_active: TextureLibrary | None = None


@contextlib.contextmanager
def use_texture_library(library: TextureLibrary | None) -> Iterator[None]:
    """While inside, the worlds draw photographs from ``library`` too (None: the scikit-image set alone)."""
    global _active
    previous, _active = _active, library
    try:
        yield
    finally:
        _active = previous


def object_textures(*, with_surfaces: bool = False) -> tuple[str, ...]:
    """The photographs an object may wear: :data:`OBJECT_TEXTURES` (with the wall, road and verge
    photographs where ``with_surfaces``), then the library's in use."""
    own = OBJECT_TEXTURES + ((WALL_TEXTURE, ROAD_TEXTURE, VERGE_TEXTURE) if with_surfaces else ())
    return own if _active is None else own + _active.names()


def texture_path(name: str) -> Path:
    """The file of the texture ``name`` (see the module docstring); TextureError where a library
    name is given and no library is in use."""
    if name.startswith(LIBRARY_PREFIX):
        if _active is None:
            raise TextureError(f"texture {name} is in a texture library, and none is in use")
        return _active.root / name.removeprefix(LIBRARY_PREFIX)
    import skimage

    return Path(skimage.__file__).parent / "data" / name
