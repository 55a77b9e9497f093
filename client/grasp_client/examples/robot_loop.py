"""A robot's control loop: stream camera frames to the grasp server, act on each frame's best grasp.

    grasp-serve &                                   # or any running server
    python -m grasp_client.examples.robot_loop --target grpc://127.0.0.1:50051 --data ../shared/data/cornell/01

The "camera" replays RGB-D frames from a Cornell/Jacquard folder (or makes
synthetic ones) at ``--fps``; the "gripper" only prints the command it would
execute. One ``StreamDetect`` call carries every frame (raw pixels, no
encoding); each result comes back in order with its frame's sequence number.
A frame without an answer within ``--frame-timeout`` stops the loop: a robot
must not act on stale perception.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from grasp_client import Camera, DeadlineExceeded, Frame, GraspClient, GraspError, dataset_frames, synthetic_frame

# Intrinsics of a Kinect-class 640x480 depth camera (Cornell was recorded with one); replace with your camera's.
KINECT = Camera(fx=570.3, fy=570.3, cx=319.5, cy=239.5)


def camera_frames(data: Path | None, fps: float, count: int) -> Iterator[Frame]:
    """Frames at ``fps`` (a real camera would block on its next exposure the same way)."""
    source = dataset_frames(data) if data is not None else [synthetic_frame(i) for i in range(8)]
    period = 1.0 / fps
    next_t = time.monotonic()
    for i, f in enumerate(itertools.islice(itertools.cycle(source), count)):
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
        yield Frame(f.rgb, f.depth, sequence=i, frame_id=f"camera_depth_optical_frame/{f.frame_id}")


def act(seq: int, grasp_pose: str) -> None:
    print(f"frame {seq:4d}: {grasp_pose}")


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Stream camera frames and act on the best grasp of each.")
    p.add_argument("--target", default="grpc://127.0.0.1:50051", help="grpc://HOST:PORT (or http://HOST:PORT)")
    p.add_argument("--data", type=Path, default=None, help="Cornell or Jacquard folder (default: synthetic frames)")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--frame-timeout", type=float, default=1.0, help="seconds a frame may wait for its answer")
    p.add_argument("--min-score", type=float, default=0.5, help="do not act on grasps scored below this")
    return p


def main(args: argparse.Namespace) -> int:
    acted = 0
    with GraspClient(args.target, timeout_s=args.frame_timeout) as client:
        frames = camera_frames(args.data, args.fps, args.frames)
        try:
            for det in client.stream(frames, camera=KINECT, top_k=3, frame_timeout_s=args.frame_timeout):
                g = det.best
                if g is None or g.score < args.min_score:
                    act(det.sequence or 0, "no grasp good enough: hold position")
                    continue
                if g.pose is not None:
                    p = g.pose
                    act(
                        det.sequence or 0,
                        f"move to ({p.x:+.3f}, {p.y:+.3f}, {p.z:.3f}) m, yaw {math.degrees(p.yaw):+.0f} deg, "
                        f"open {p.width * 100:.1f} cm (score {g.score:.2f}, {det.timing_ms.get('total', 0):.1f} ms)",
                    )
                else:
                    act(det.sequence or 0, f"grasp at pixel ({g.x:.0f}, {g.y:.0f}) but no valid depth there: skip")
                acted += 1
        except DeadlineExceeded as exc:
            print(f"perception too slow, stopping the arm: {exc}", file=sys.stderr)
            return 1
        except GraspError as exc:
            print(f"grasp server error {exc.code}: {exc.message}", file=sys.stderr)
            return 1
    print(f"{acted} frames acted on")
    return 0


if __name__ == "__main__":
    sys.exit(main(get_args_parser().parse_args()))
