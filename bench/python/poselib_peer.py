"""PoseLib's absolute-pose RANSAC as the peer of lodestar's pose benchmark.

Usage: poselib_peer.py PROBLEMS.json

PROBLEMS.json (written by lodestar-bench's pose_vs_poselib):
  {"ransac": {"max_reproj_error": px, "success_prob": p,
              "min_iterations": n, "max_iterations": n},
   "problems": [{"camera": [fx, fy, cx, cy], "width": w, "height": h,
                 "pixels": [[u, v], ...], "points": [[x, y, z], ...],
                 "order": [i, ...]}]}

"order" is the correspondences sorted best match first (for PROSAC).

Then one command per line on stdin, one JSON answer per line on stdout:
  run K REPS PROGRESSIVE   -> {"k": K, "times_us": [...], "centre": [x, y, z],
                               "inliers": n, "iterations": n}
  quit
PROGRESSIVE is 1 to pass the correspondences best first with PoseLib's
progressive_sampling (PROSAC), 0 for its default uniform sampling. Each
repetition times estimate_absolute_pose alone (perf_counter_ns around the
call); the arrays are built once, when the file is read.
"""

import json
import sys
import time

import numpy as np
import poselib


def main():
    with open(sys.argv[1]) as f:
        spec = json.load(f)
    ransac = spec["ransac"]
    problems = []
    for p in spec["problems"]:
        fx, fy, cx, cy = p["camera"]
        camera = {
            "model": "PINHOLE",
            "width": int(p["width"]),
            "height": int(p["height"]),
            "params": [fx, fy, cx, cy],
        }
        pixels = np.ascontiguousarray(p["pixels"], dtype=np.float64)
        points = np.ascontiguousarray(p["points"], dtype=np.float64)
        order = np.asarray(p["order"], dtype=np.int64)
        problems.append(
            {
                "camera": camera,
                "uniform": (pixels, points),
                "sorted": (
                    np.ascontiguousarray(pixels[order]),
                    np.ascontiguousarray(points[order]),
                ),
            }
        )
    print(json.dumps({"ready": len(problems), "poselib": poselib.__version__}), flush=True)
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "quit":
            break
        if words[0] != "run" or len(words) != 4:
            print(json.dumps({"error": f"unknown command: {line.strip()}"}), flush=True)
            continue
        k, reps, progressive = int(words[1]), int(words[2]), words[3] == "1"
        problem = problems[k]
        pixels, points = problem["sorted" if progressive else "uniform"]
        opt = {
            "max_reproj_error": ransac["max_reproj_error"],
            "success_prob": ransac["success_prob"],
            "min_iterations": ransac["min_iterations"],
            "max_iterations": ransac["max_iterations"],
            "progressive_sampling": progressive,
            "max_prosac_iterations": ransac["max_iterations"],
            "seed": k,
        }
        times = []
        for _ in range(reps):
            start = time.perf_counter_ns()
            pose, info = poselib.estimate_absolute_pose(
                pixels, points, problem["camera"], opt, {}
            )
            times.append((time.perf_counter_ns() - start) / 1000.0)
        print(
            json.dumps(
                {
                    "k": k,
                    "times_us": times,
                    "centre": [float(c) for c in pose.center()],
                    "inliers": int(info["num_inliers"]),
                    "iterations": int(info["iterations"]),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
