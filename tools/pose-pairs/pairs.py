#!/usr/bin/env python3
"""Per view pair translation-direction and rotation errors of a prediction stage against the
manifest poses, binned by parallax at the map resolution (docs/results/2026-12-18-7scenes.md, "Translation, measured per view pair").

Needs numpy. Export the tables with ott3r query --format json:
  ott3r query R.yaml --format json "SELECT sample_id, \"view\", split, strategy, frame, width, pose FROM \"student.views\" WHERE split='test'" > views.json
  ott3r query R.yaml --format json "SELECT split, frame, pose FROM \"dataset.manifest\"" > poses.json
  python3 tools/pose-pairs/pairs.py views.json poses.json [--fx 585 --image-width 640 --depth 1.9]
Poses are camera-to-world [R|t]; errors as eval defines them (schemas/eval.md), the rotation block
projected onto a rotation first."""
import argparse
import json

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("views")
ap.add_argument("poses")
ap.add_argument("--fx", type=float, default=585.0, help="focal length in source pixels")
ap.add_argument("--image-width", type=float, default=640.0, help="source image width")
ap.add_argument("--depth", type=float, default=1.9, help="scene median depth (metres)")
a = ap.parse_args()
views = json.load(open(a.views))
gt = {(p["split"], p["frame"]): np.array(p["pose"]).reshape(3, 4) for p in json.load(open(a.poses))}


def rigid(m):
    # Nearest rotation (7-Scenes' KinectFusion rotations are scaled by about 0.9999).
    u, _, vt = np.linalg.svd(m[:, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, 2] *= -1
        r = u @ vt
    o = m.copy()
    o[:, :3] = r
    return o


def w2c(c2w):
    r, t = c2w[:, :3], c2w[:, 3]
    e = np.eye(4)
    e[:3, :3] = r.T
    e[:3, 3] = -r.T @ t
    return e


def truth(v):
    # A `val` sample's frames are the training sequence's held-out tail: the manifest lists
    # them under the sequence's own split.
    key = (v["split"], v["frame"])
    return gt[key] if key in gt or v["split"] != "val" else gt[("train", v["frame"])]


rows = []
by = {}
for v in views:
    by.setdefault(v["sample_id"], []).append(v)
for vs in by.values():
    vs.sort(key=lambda v: v["view"])
    for i in range(len(vs)):
        for j in range(i + 1, len(vs)):
            p = [rigid(np.array(vs[k]["pose"]).reshape(3, 4)) for k in (i, j)]
            g = [rigid(truth(vs[k])) for k in (i, j)]
            rp = w2c(p[1]) @ np.linalg.inv(w2c(p[0]))
            rg = w2c(g[1]) @ np.linalg.inv(w2c(g[0]))
            tp, tg = rp[:3, 3], rg[:3, 3]
            cos = abs(tp @ tg) / (np.linalg.norm(tp) * np.linalg.norm(tg) + 1e-15)
            t_err = np.degrees(np.arccos(np.clip(cos, 0, 1)))  # up to sign, [0, 90]
            rr = rp[:3, :3].T @ rg[:3, :3]
            r_err = np.degrees(np.arccos(np.clip((np.trace(rr) - 1) / 2, -1, 1)))
            baseline = np.linalg.norm(g[0][:, 3] - g[1][:, 3])
            fx = a.fx * vs[i]["width"] / a.image_width
            rows.append((vs[i]["strategy"] == "strided", baseline * fx / a.depth, t_err, r_err, baseline))
rows = np.array(rows, dtype=float)


def show(name, keep):
    r = rows[keep]
    if len(r) == 0:
        return
    print(
        f"{name:22s} pairs {len(r):4d}  baseline {np.median(r[:, 4]) * 100:5.1f} cm  parallax {np.median(r[:, 1]):5.1f} px"
        f" | RTA@15 {np.mean(r[:, 2] < 15) * 100:5.1f}  RTA@30 {np.mean(r[:, 2] < 30) * 100:5.1f}  t-err {np.median(r[:, 2]):5.1f}"
        f" | RRA@5 {np.mean(r[:, 3] < 5) * 100:5.1f}  r-err {np.median(r[:, 3]):5.2f}"
    )


show("all", np.ones(len(rows), bool))
show("temporal", rows[:, 0] == 0)
show("strided", rows[:, 0] == 1)
for lo, hi in [(0, 1), (1, 2), (2, 5), (5, 10), (10, 20), (20, np.inf)]:
    show(f"parallax {lo}-{hi} px", (rows[:, 1] >= lo) & (rows[:, 1] < hi))
