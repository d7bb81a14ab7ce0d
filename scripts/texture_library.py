"""Build the texture library the synthetic worlds draw photographs from (``hsm_train --render N
--textures DIR``; :mod:`hsm_ros.datasets.textures`).

    python scripts/texture_library.py --out DIR [--install] [--sources wallpapers games real]

Sources (each a group of Debian packages or folders; licences in docs/training.md):
- wallpapers: gnome-backgrounds, mate-backgrounds, plasma-workspace-wallpapers (photographs and
  graphics; the largest picture of each wallpaper);
- games: the surface textures of openarena-081-textures, ufoai-textures and nexuiz-textures
  (photographed brick, concrete, wood, metal, ground, foliage), their normal, gloss and glow maps
  left out;
- real: the left views of ../shared/real-train and ../shared/real-unlabeled (never ../shared/real,
  the validation pairs).

``--install`` first installs the packages with apt-get (root). Every picture is kept only if it is
at least 128 px on its shorter side and has detail to match on (mean absolute Laplacian of its
grey image at most 512 px across, at least ``--min-detail`` grey levels: smooth gradients and flat
graphics teach nothing a stereo matcher needs). Kept pictures are written as RGB JPEG, at most
1024 px on the longer side, to DIR/<source>/, and DIR/index.json lists them, written last.
"""

from __future__ import annotations

import argparse
import io
import json
import re
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"wallpapers": ("gnome-backgrounds", "mate-backgrounds", "plasma-workspace-wallpapers"),
            "games": ("openarena-081-textures", "ufoai-textures", "nexuiz-textures"), "real": ()}
GAME_ARCHIVES = ("/usr/share/games/openarena/baseoa/pak4-textures.pk3", "/usr/share/games/ufoai/base/0textures.pk3",
                 "/usr/share/games/nexuiz/data/textures.pk3")
WALLPAPER_FOLDERS = ("/usr/share/backgrounds", "/usr/share/wallpapers")
#: Game texture files that are not a surface's colours: normal, height, gloss, specular, glow maps.
NOT_COLOUR = re.compile(r"(_(nm|sm|norm|normal|bump|gloss|spec|glow|luma|height|h|n|s|g|mask|alpha)\d*$)|"
                        r"(^(sky|env|fog|flare|light|lamp|beam|gradient|gfx)|blend|glow|corona)", re.IGNORECASE)
#: A wallpaper's size variants: "Elephants_3840x2160.jpg", "Altai/contents/images/5120x2880.png".
SIZE_SUFFIX = re.compile(r"[_-]?\d{3,5}x\d{3,5}$")
PICTURE = (".jpg", ".jpeg", ".png", ".tga", ".webp")
MAX_SIDE, MIN_SIDE = 1024, 128


def pictures_of_wallpapers() -> Iterator[tuple[str, str, bytes]]:
    """``(name, origin, bytes)`` of the largest picture of each wallpaper."""
    largest: dict[str, Path] = {}
    for folder in WALLPAPER_FOLDERS:
        for path in sorted(Path(folder).rglob("*")):
            if path.suffix.lower() not in PICTURE or "screenshot" in path.name:
                continue
            # plasma: Name/contents/images/WxH.ext; mate, gnome: Name[_WxH].ext
            key = path.parts[4] if "contents" in path.parts else SIZE_SUFFIX.sub("", path.stem)
            if key not in largest or path.stat().st_size > largest[key].stat().st_size:
                largest[key] = path
    for key, path in sorted(largest.items()):
        yield key, str(path), path.read_bytes()


def pictures_of_games() -> Iterator[tuple[str, str, bytes]]:
    for archive in GAME_ARCHIVES:
        if not Path(archive).is_file():
            continue
        with zipfile.ZipFile(archive) as pack:
            for member in sorted(pack.namelist()):
                stem = Path(member).stem
                if Path(member).suffix.lower() in PICTURE and not NOT_COLOUR.search(stem):
                    yield f"{Path(archive).parent.parent.name}_{Path(member).parent.name}_{stem}", f"{archive}:{member}", \
                        pack.read(member)


def pictures_of_real(shared: Path) -> Iterator[tuple[str, str, bytes]]:
    for folder in ("real-train", "real-unlabeled"):
        for path in sorted((shared / folder).glob("*/left/*.png")):
            yield f"{folder}_{path.stem}", str(path), path.read_bytes()


def detail(grey: np.ndarray) -> float:
    """Mean absolute Laplacian (grey levels) of ``grey`` brought to at most 512 px across."""
    scale = min(1.0, 512 / max(grey.shape))
    small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey
    return float(np.abs(cv2.Laplacian(small.astype(np.float32), cv2.CV_32F)).mean())


def keep(data: bytes, *, min_detail: float) -> tuple[np.ndarray, float] | None:
    """The picture as RGB uint8 at most :data:`MAX_SIDE` across and its detail, or None where it is
    unreadable, too small or too smooth."""
    try:
        with Image.open(io.BytesIO(data)) as opened:
            image = np.asarray(opened.convert("RGB"))
    except (OSError, ValueError, Image.DecompressionBombError):
        return None
    if min(image.shape[:2]) < MIN_SIDE:
        return None
    scale = min(1.0, MAX_SIDE / max(image.shape[:2]))
    if scale < 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    value = detail(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    return (image, value) if value >= min_detail else None


def install(sources: list[str]) -> None:
    packages = [package for source in sources for package in PACKAGES[source]]
    if packages:
        subprocess.run(["apt-get", "install", "-y", "-q", "--no-install-recommends", *packages], check=True)


def licences(sources: list[str]) -> dict[str, str]:
    """Each package's licence names from its Debian copyright file."""
    found = {}
    for package in (package for source in sources for package in PACKAGES[source]):
        copyright_file = Path("/usr/share/doc") / package / "copyright"
        names = sorted(set(re.findall(r"^Licen[cs]e:\s*(\S+)", copyright_file.read_text(errors="replace"), re.M))) \
            if copyright_file.is_file() else []
        found[package] = ", ".join(names) or "see its copyright file"
    if "real" in sources:
        found["real"] = "ETH3D and Middlebury: research use (see ../shared/real-train/README.md)"
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="the library's folder")
    parser.add_argument("--sources", nargs="+", choices=tuple(PACKAGES), default=list(PACKAGES))
    parser.add_argument("--install", action="store_true", help="apt-get install the sources' packages first (root)")
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared", help="the folder with real-train/")
    parser.add_argument("--min-detail", type=float, default=4.0, metavar="LEVELS",
                        help="the least mean absolute Laplacian a kept picture has (default 4)")
    args = parser.parse_args(argv)
    if args.install:
        install(args.sources)
    readers = {"wallpapers": pictures_of_wallpapers, "games": pictures_of_games,
               "real": lambda: pictures_of_real(args.shared)}
    entries, seen = [], 0
    for source in args.sources:
        folder = args.out / source
        folder.mkdir(parents=True, exist_ok=True)
        for name, origin, data in tqdm(readers[source](), desc=source, unit="picture"):
            seen += 1
            kept = keep(data, min_detail=args.min_detail)
            if kept is None:
                continue
            image, value = kept
            file = f"{source}/{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}.jpg"
            cv2.imwrite(str(args.out / file), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
            entries.append({"file": file, "source": source, "origin": origin, "width": image.shape[1],
                            "height": image.shape[0], "detail": round(value, 2)})
    if not entries:
        print(f"texture_library: no picture kept of {seen} (are the packages installed? --install)", file=sys.stderr)
        return 1
    counts = {source: sum(entry["source"] == source for entry in entries) for source in args.sources}
    index = {"sources": counts, "licences": licences(args.sources), "min_detail": args.min_detail,
             "textures": entries}
    (args.out / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    print(f"{len(entries)} of {seen} pictures kept in {args.out} ({', '.join(f'{k} {v}' for k, v in counts.items())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
