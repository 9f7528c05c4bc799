#!/usr/bin/env python3
"""A manifest CSV (schemas/manifest.md) for a Strecha et al. multi-view scene.

    python3 tools/strecha/manifest.py /path/to/fountain-P11 work/strecha/fountain-P11.csv

Reads `images/NNNN.jpg` and `gt_dense_cameras/NNNN.jpg.camera` (lines 1-3 K, line 4
distortion, lines 5-7 R with the camera axes as columns in world coordinates, i.e. the
camera-to-world rotation, line 8 the camera centre C in metres, line 9 width height) and writes
one row per image: image (absolute path), scene, dataset `strecha`, split `test`, K (row-major),
pose = [R | C] camera-to-world (OpenCV axes, as the projection P = K [R^T | -R^T C] says).
Standard library only. Every malformed camera file is named with its line.
"""
import csv
import math
import os
import sys


def fail(msg):
    sys.exit(f"strecha manifest: {msg}")


def read_camera(path):
    with open(path) as f:
        lines = [l.split() for l in f.read().splitlines()]
    if len(lines) < 9:
        fail(f"{path}: {len(lines)} lines, a camera file has 9 (K, distortion, R, C, size)")
    want = [3, 3, 3, 3, 3, 3, 3, 3, 2]
    rows = []
    for i, (l, n) in enumerate(zip(lines, want)):
        if len(l) < n:
            fail(f"{path}:{i + 1}: expected {n} numbers, found {len(l)}")
        try:
            rows.append([float(x) for x in l[:n]])
        except ValueError as e:
            fail(f"{path}:{i + 1}: {e}")
    k, r, c, size = rows[0:3], rows[4:7], rows[7], rows[8]
    for i in range(3):
        for j in range(3):
            dot = sum(r[a][i] * r[a][j] for a in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-3:
                fail(f"{path}:5: R is not a rotation (columns {i}, {j}: dot {dot:.5f})")
    if not all(math.isfinite(x) for x in c) or k[0][0] <= 0 or k[1][1] <= 0:
        fail(f"{path}: non-finite centre or non-positive focal length")
    pose = [r[0][0], r[0][1], r[0][2], c[0], r[1][0], r[1][1], r[1][2], c[1], r[2][0], r[2][1], r[2][2], c[2]]
    return k, pose, (int(size[0]), int(size[1]))


def main():
    if len(sys.argv) != 3:
        fail("usage: manifest.py SCENE_DIR OUT.csv")
    root, out = os.path.abspath(sys.argv[1]), sys.argv[2]
    cams = os.path.join(root, "gt_dense_cameras")
    imgs = os.path.join(root, "images")
    for d in (cams, imgs):
        if not os.path.isdir(d):
            fail(f"`{d}` is not a folder (expected a Strecha scene with images/ and gt_dense_cameras/)")
    names = sorted(n for n in os.listdir(imgs) if n.lower().endswith((".jpg", ".png")))
    if not names:
        fail(f"`{imgs}` holds no .jpg or .png image")
    scene = os.path.basename(root.rstrip("/"))
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "scene", "dataset", "split", "frame", "width", "height", "K", "pose"])
        for i, n in enumerate(names):
            cam = os.path.join(cams, n + ".camera")
            if not os.path.isfile(cam):
                fail(f"`{cam}` is missing (the camera of `{n}`)")
            k, pose, (wd, ht) = read_camera(cam)
            flat_k = " ".join(repr(x) for row in k for x in row)
            w.writerow([os.path.join(imgs, n), scene, "strecha", "test", i, wd, ht, flat_k, " ".join(repr(x) for x in pose)])
    print(f"{out}: {len(names)} images of `{scene}`")


if __name__ == "__main__":
    main()
