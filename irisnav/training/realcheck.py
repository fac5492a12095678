"""Check a model on real eye photos (no annotation): how many get a plausible iris box, and an overlay
contact sheet to look at."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from services.detect.core import Detection, Detector, choose_eye

TILE_W = 240
COLORS = {"iris": (0, 220, 0), "sclera": (0, 160, 255)}


def plausible_iris(iris: Detection | None, sclera: Detection | None, size: tuple[int, int]) -> bool:
    """An iris box that could be right in an eye photo: roundish, a sensible fraction of the image,
    and inside the sclera box when there is one. (What a person checks at a glance; the overlay decides.)"""
    if iris is None:
        return False
    w, h = iris.size
    ok = 0.6 <= w / max(h, 1e-9) <= 1.67 and 0.08 * size[0] <= w <= 0.7 * size[0]
    cx, cy = iris.center
    return ok and (sclera is None or (sclera.x0 <= cx <= sclera.x1 and sclera.y0 <= cy <= sclera.y1))


def draw(img: NDArray[np.uint8], dets: list[Detection], names: dict[int, str]) -> NDArray[np.uint8]:
    out = img.copy()
    for d in dets:
        name = names.get(d.class_id, "?")
        c = COLORS.get(name, (255, 0, 255))
        cv2.rectangle(out, (round(d.x0), round(d.y0)), (round(d.x1), round(d.y1)), c, 1, cv2.LINE_AA)
        cv2.putText(out, f"{name[0]}{d.score:.2f}", (round(d.x0) + 2, max(10, round(d.y0) - 2)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, c, 1, cv2.LINE_AA)
    return out


def contact_sheet(tiles: list[NDArray[np.uint8]], cols: int = 6) -> NDArray[np.uint8]:
    scaled = [cv2.resize(t, (TILE_W, round(t.shape[0] * TILE_W / t.shape[1])), interpolation=cv2.INTER_AREA)
              for t in tiles]
    h = max(t.shape[0] for t in scaled)
    padded = [cv2.copyMakeBorder(t, 0, h - t.shape[0] + 4, 0, 4, cv2.BORDER_CONSTANT, value=(0, 0, 0)) for t in scaled]
    padded += [np.zeros_like(padded[0])] * (-len(padded) % cols)
    return np.vstack([np.hstack(padded[i: i + cols]) for i in range(0, len(padded), cols)])


def check_real(detector: Detector, folder: Path, overlay: Path | None) -> dict[str, object]:
    """Run ``detector`` on every image in ``folder``; count plausible iris boxes; write the overlay sheet."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
    if not files:
        raise ValueError(f"real-photo folder {folder} has no images")
    rows, tiles = [], []
    for f in files:
        read = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if read is None:
            raise ValueError(f"real photo {f} cannot be read")
        img = np.asarray(read, dtype=np.uint8)
        dets = detector.detect(img)
        iris, sclera = choose_eye(dets, detector.iris_id, detector.sclera_id)
        chosen = [d for d in (iris, sclera) if d is not None]
        good = plausible_iris(iris, sclera, (img.shape[1], img.shape[0]))
        rows.append({"file": f.name, "plausible": good,
                     "boxes": [[detector.names[d.class_id], round(d.score, 3), round(d.x0, 1), round(d.y0, 1),
                                round(d.x1, 1), round(d.y1, 1)] for d in chosen]})
        tile = draw(img, chosen, detector.names)
        cv2.putText(tile, f.stem, (2, tile.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 255) if good else (0, 0, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    if overlay is not None:
        overlay.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(overlay), contact_sheet(tiles))
    return {"images": len(files), "plausible": sum(bool(r["plausible"]) for r in rows), "per_image": rows}
