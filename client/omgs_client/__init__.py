"""omgs client: the SDK and the ``omgs-client`` command line of the omgs mapping server. Needs no torch.

    from omgs_client import OmgsClient, open_source
    with OmgsClient("http://127.0.0.1:8000", api_key="k") as c:
        src = open_source("walk.mp4", fps=10, resize=320)
        s = c.create_session(intrinsics=src.intrinsics)
        with c.stream(s.session_id) as st:
            for answer in st.stream(src):
                print(answer.seq, answer.kind)
        c.finalize(s.session_id)
        c.export_map(s.session_id, "map.ply")
"""

from .camera import CameraIntrinsics
from .client import AsyncOmgsClient, OmgsClient, QueryResult, Trajectory, make_view
from .errors import (
    AuthError,
    BadRequest,
    Conflict,
    ConnectionFailed,
    NotFound,
    NotReady,
    OmgsError,
    RateLimited,
    ServerBusy,
    ServerError,
    SessionBusy,
    SessionFinalized,
    StreamError,
    TextQueriesUnavailable,
)
from .sources import FrameSource, ImageFolderSource, SourceFrame, VideoSource, open_source
from .stream import AsyncFrameStreamer, FrameError, FrameStreamer, Pose, Skipped, StreamStats

__version__ = "0.1.0"

__all__ = [
    "OmgsClient", "AsyncOmgsClient", "QueryResult", "Trajectory", "make_view", "CameraIntrinsics",
    "FrameStreamer", "AsyncFrameStreamer", "Pose", "Skipped", "FrameError", "StreamStats",
    "FrameSource", "VideoSource", "ImageFolderSource", "SourceFrame", "open_source",
    "OmgsError", "AuthError", "NotFound", "BadRequest", "Conflict", "SessionBusy", "NotReady", "SessionFinalized",
    "TextQueriesUnavailable", "ServerBusy", "RateLimited", "ServerError", "ConnectionFailed", "StreamError",
]
