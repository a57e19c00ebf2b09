"""Deterministic procedural textures rich in corners and blobs, so ORB finds many stable keypoints.

Every geom of every object gets its own cube texture (six distinct faces laid out in MuJoCo's
``.U..LFRB.D..`` cross), so no two surfaces of an object share features.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["face_image", "cube_texture_png", "CUBE_LAYOUT"]

CUBE_LAYOUT = ".U..LFRB.D.."  # MuJoCo gridlayout for gridsize="3 4"


def face_image(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One texture tile (size, size, 3) uint8 RGB: smooth colour field, shapes, strokes and glyphs."""
    base = rng.uniform(60, 200, size=3)
    coarse = rng.normal(0.0, 40.0, size=(6, 6, 3))
    field = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    img = np.clip(base + field, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(18, 28))):
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        kind = rng.integers(0, 4)
        cx, cy = (int(v) for v in rng.integers(0, size, size=2))
        s = int(rng.integers(size // 24, size // 7))
        if kind == 0:
            cv2.circle(img, (cx, cy), s, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (cx - s, cy - s // 2), (cx + s, cy + s // 2), colour, -1)
        elif kind == 2:
            pts = (np.array([cx, cy]) + rng.integers(-s, s + 1, size=(3, 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        else:
            d = rng.integers(-2 * s, 2 * s + 1, size=2)
            cv2.line(img, (cx, cy), (cx + int(d[0]), cy + int(d[1])), colour, int(rng.integers(2, 6)), cv2.LINE_AA)
    glyphs = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&@"
    for _ in range(int(rng.integers(4, 8))):
        text = "".join(rng.choice(list(glyphs), size=int(rng.integers(1, 4))))
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        org = tuple(int(v) for v in rng.integers(0, size - size // 8, size=2))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.3)) * size / 256,
                    colour, int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def cube_texture_png(seed: int, tile: int = 256) -> bytes:
    """PNG bytes of a (3 tile, 4 tile) cube-texture cross with six distinct faces from ``seed``."""
    rng = np.random.default_rng(seed)
    img = np.zeros((3 * tile, 4 * tile, 3), np.uint8)
    for k, ch in enumerate(CUBE_LAYOUT):
        if ch == ".":
            continue
        r, c = divmod(k, 4)
        img[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = face_image(rng, tile)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()
