"""Completes one pedestrian whose left wrist and left ankle are hidden, and prints what came back.

    pip install ./clients/python                     # the client, from the repository root
    scripts/serve &                                  # the service (HTTP :8080, gRPC :50051)
    python clients/python/examples/complete.py                             # HTTP, :8080
    python clients/python/examples/complete.py --url grpc://localhost:50051

The pose is COCO-17 (what YOLO-pose and RTMPose give): x, y in pixels and the detector's
confidence; a keypoint under --min-confidence counts as missing. With ultralytics it would be
``client.complete(model(image)[0], min_confidence=0.5)``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from sdrgain_client import Client, SdrGainError

POSE = np.array(
    [[320, 110, .9], [328, 102, .8], [312, 102, .85], [338, 106, .7], [302, 106, .6],
     [352, 150, .9], [288, 150, .9], [362, 200, .8], [278, 200, .8], [366, 245, .1],
     [274, 245, .7], [342, 250, .9], [298, 250, .9], [340, 320, .8], [296, 320, .8],
     [0, 0, 0], [294, 390, .7]]
)  # fmt: skip
"""l_wrist (9) detected with confidence 0.1, l_ankle (15) not detected at all."""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://localhost:8080", help="http://… or grpc://…")
    parser.add_argument("--min-confidence", type=float, default=0.3)
    args = parser.parse_args()
    with Client(args.url, min_confidence=args.min_confidence) as client:
        try:
            done = client.complete(POSE[None])  # one frame with one person: (1, 17, 3)
        except SdrGainError as e:
            print(f"the server said no: {e} (field: {e.field})", file=sys.stderr)
            return 1
    print(f"{done.model}, layout {done.layout}, part status {done.parts[0]}")
    levels = " / ".join(f"r{round(p * 100)}" for p in done.radius_levels)
    for j, name in enumerate(done.names):
        x, y, c = done.keypoints[0, j]
        if done.imputed[0, j]:
            radii = " / ".join(f"{r:.1f}" for r in done.radius[0, j])
            print(f"  {name:<11} imputed   ({x:6.1f}, {y:6.1f})  {levels}: {radii} px")
        elif done.missing[0, j]:
            print(f"  {name:<11} missing   (not completed)")
        else:
            print(f"  {name:<11} observed  ({x:6.1f}, {y:6.1f})  c {c:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
