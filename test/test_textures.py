"""The texture library: what it refuses, and that the worlds wear its photographs while it is in
use (and exactly what they wore before without one)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hsm_ros.datasets.textures import (
    LIBRARY_PREFIX,
    OBJECT_TEXTURES,
    TextureError,
    TextureLibrary,
    object_textures,
    texture_path,
    use_texture_library,
)

MAGENTA = (255, 0, 255)


def _library(root, *, colour=MAGENTA, files=("games/flat.jpg",)):
    for name in files:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        picture = np.zeros((160, 160, 3), np.uint8)
        picture[:] = colour[::-1]  # BGR on disk
        cv2.imwrite(str(root / name), picture)
    (root / "index.json").write_text(json.dumps({"textures": [{"file": name} for name in files]}))
    return TextureLibrary.open(root)


def test_a_folder_that_is_not_a_library_or_lacks_a_listed_file_is_refused(tmp_path):
    with pytest.raises(TextureError, match="is not a texture library"):
        TextureLibrary.open(tmp_path)
    _library(tmp_path)
    (tmp_path / "games" / "flat.jpg").unlink()
    with pytest.raises(TextureError, match="lists games/flat.jpg, which is not in"):
        TextureLibrary.open(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"textures": []}))
    with pytest.raises(TextureError, match="lists no texture"):
        TextureLibrary.open(tmp_path)


def test_the_library_is_drawn_from_only_while_it_is_in_use(tmp_path):
    library = _library(tmp_path)
    assert object_textures() == OBJECT_TEXTURES
    with use_texture_library(library):
        assert object_textures()[-1] == LIBRARY_PREFIX + "games/flat.jpg"
        assert texture_path(object_textures()[-1]) == tmp_path / "games" / "flat.jpg"
    assert object_textures() == OBJECT_TEXTURES
    with pytest.raises(TextureError, match="none is in use"):
        texture_path(LIBRARY_PREFIX + "games/flat.jpg")


def test_a_pool_rendered_with_a_library_wears_its_photographs_and_keeps_to_it(tmp_path):
    """Bug caught: render_pool not putting the library in use (``use_texture_library(None)``): no
    scene would show the library's magenta."""
    from hsm_ros.training.data import render_pool

    library = _library(tmp_path / "library", files=tuple(f"games/flat_{n}.jpg" for n in range(40)))

    def magenta_share(paths):
        shares = []
        for path in paths:
            left = np.load(path)["left"].astype(int)
            shares.append(float(((left[..., 0] > 120) & (left[..., 2] > 120) & (left[..., 1] < 40)).mean()))
        return max(shares)

    dressed = render_pool(tmp_path / "dressed", count=3, width=128, height=96, max_disparity=32, seed=2, mesh_share=0.0,
                          textures=library, progress=False)
    plain = render_pool(tmp_path / "plain", count=3, width=128, height=96, max_disparity=32, seed=2, mesh_share=0.0,
                        progress=False)
    assert magenta_share(dressed) > 0.2 and magenta_share(plain) == 0.0
    assert json.loads((tmp_path / "dressed" / "textures.json").read_text())["digest"] == library.digest
    with pytest.raises(ValueError, match="was rendered with the textures of .*library, not scikit-image alone"):
        render_pool(tmp_path / "dressed", count=4, width=128, height=96, max_disparity=32, seed=2, progress=False)


def test_hsm_train_textures_needs_render_and_a_library(tmp_path):
    from hsm_ros.cli.train import main

    assert main(["--out", str(tmp_path / "run"), "--pool", str(tmp_path / "pool"), "--textures", str(tmp_path)]) == 2
    assert main(["--out", str(tmp_path / "run"), "--pool", str(tmp_path / "pool"), "--render", "1",
                 "--textures", str(tmp_path), "--validation-dataset", "skimage:motorcycle"]) == 2
