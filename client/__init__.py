"""Python client of the grasp service (HTTP and gRPC, sync and asyncio) and the ``grasp-loadtest`` script.

from client import GraspClient
with GraspClient("grpc://127.0.0.1:50051") as c:
    print(c.detect("pcd0100r.png", "pcd0100d.tiff").best)
"""

from client.frames import Frame, dataset_frames, synthetic_frame
from client.grasp_client import AsyncGraspClient, GraspClient
from client.http_transport import Camera
from client.retry import RetryPolicy
from client.types import Category, DeadlineExceeded, Detection, Grasp, GraspError, Pose, Unavailable

__all__ = [
    "AsyncGraspClient",
    "Camera",
    "Category",
    "DeadlineExceeded",
    "Detection",
    "Frame",
    "Grasp",
    "GraspClient",
    "GraspError",
    "Pose",
    "RetryPolicy",
    "Unavailable",
    "dataset_frames",
    "synthetic_frame",
]
