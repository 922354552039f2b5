#!/usr/bin/env python3
"""Run OpenCV's PnP on a `trolley eval-perception --dump FILE` document and print the same figures.

    pip install -r robot/tools/requirements.txt
    python3 robot/tools/opencv_pnp.py dump.json

Errors as in the Rust evaluation: distance between the true and estimated trolley origins, and the
heading difference of the trolley x axes projected on the floor (camera mounted level, so the floor
normal is the camera's -y axis). A case fails when OpenCV raises or returns no pose.
"""
import json
import math
import sys
import time

import cv2
import numpy as np

# floor-aligned axes -> camera axes (perception.md); its transpose maps camera -> floor
R_FC = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float)


def heading(R):
    x = R_FC.T @ R @ np.array([1.0, 0.0, 0.0])
    return math.atan2(x[1], x[0])


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def solve(method, obj, img, K):
    if method == "EPnP":
        ok, r, t = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
        return (r, t) if ok else None
    if method == "EPnP + LM":
        ok, r, t = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
        if not ok:
            return None
        r, t = cv2.solvePnPRefineLM(obj, img, K, None, r, t)
        return r, t
    if method == "RANSAC(EPnP) + LM":
        ok, r, t, inl = cv2.solvePnPRansac(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP,
                                           reprojectionError=8.0, iterationsCount=100)
        if not ok or inl is None or len(inl) < 4:
            return None
        idx = inl.ravel()
        r, t = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, r, t)
        return r, t
    raise ValueError(method)


def main(path):
    doc = json.load(open(path))
    K = np.array(doc["camera_matrix"], dtype=float)
    model = np.array(doc["object_points"], dtype=float)
    methods = ["EPnP", "EPnP + LM", "RANSAC(EPnP) + LM"]
    by_scenario = {}
    for case in doc["cases"]:
        by_scenario.setdefault(case.get("scenario", "all"), []).append(case)
    for scenario, cases in by_scenario.items():
        print(f"{scenario}: {len(cases)} cases")
        for method in methods:
            pos, yaw, ranges, fails, elapsed = [], [], [], 0, 0.0
            for case in cases:
                keep = [i for i, p in enumerate(case["image_points"]) if p is not None]
                if len(keep) < 4:
                    fails += 1
                    continue
                obj = model[keep].astype(np.float64)
                img = np.array([case["image_points"][i] for i in keep], dtype=np.float64)
                start = time.perf_counter()
                try:
                    res = solve(method, obj, img, K)
                except cv2.error:
                    res = None
                elapsed += time.perf_counter() - start
                if res is None:
                    fails += 1
                    continue
                R, _ = cv2.Rodrigues(res[0])
                t = res[1].ravel()
                Rt = np.array(case["truth"]["R"])
                tt = np.array(case["truth"]["t"])
                pos.append(float(np.linalg.norm(t - tt)))
                ranges.append(math.hypot(tt[0], tt[2]))
                yaw.append(abs(wrap(heading(R) - heading(Rt))))
            n = max(len(pos), 1)
            # gross as in the Rust report: position error > max(0.25 m, 5 % of the range) or yaw > 0.25 rad
            gross = sum(1 for p, y, r in zip(pos, yaw, ranges) if p > max(0.25, 0.05 * r) or y > 0.25)
            print(f"  {method:<20} pos {sum(pos) / n:.4f} m  yaw {sum(yaw) / n:.4f} rad  "
                  f"fail {100 * fails / len(cases):.1f} %  gross {gross} ({100 * gross / n:.1f} %)  "
                  f"{1e6 * elapsed / max(len(cases) - fails, 1):.1f} us per call (from Python, not comparable)")


if __name__ == "__main__":
    main(sys.argv[1])
