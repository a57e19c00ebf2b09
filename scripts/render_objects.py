"""Render the six objects in their nominal poses into one picture (docs/images/objects.png).

    python scripts/render_objects.py [--out docs/images/objects.png] [--size 512]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from tqdm import tqdm

from jaxreorient.viz import draw_box_and_axes
from sim import OBJECT_NAMES, CameraConfig, SimWorld


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/images/objects.png")
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    tiles = []
    for name in tqdm(OBJECT_NAMES, desc="rendering"):
        with SimWorld(name, camera=CameraConfig(width=args.size, height=args.size)) as w:
            f = w.render(depth=False, segmentation=False)
            T_cam_obj = np.linalg.inv(f.T_world_cam) @ w.object_pose()
            img = draw_box_and_axes(f.rgb, f.K, T_cam_obj, w.spec.bbox_size, thickness=1)
            cv2.putText(img, name, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (20, 20, 20), 2, cv2.LINE_AA)
            tiles.append(img)
    grid = np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])])
    cv2.imwrite(args.out, cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
