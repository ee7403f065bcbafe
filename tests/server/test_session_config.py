"""A session's engine config: the server's base, the mode's defaults, then the session's overrides."""

from __future__ import annotations

from omgs_engine.config import OmgsConfig
from omgs_server.manager import session_config


def test_live_sessions_do_not_wait_for_the_adjustment_unless_asked():
    base = OmgsConfig()
    assert base.tracking.classical.wait_for_ba is True
    assert session_config(base, "upload", {}).tracking.classical.wait_for_ba is True
    live = session_config(base, "live", {})
    assert live.tracking.classical.wait_for_ba is False
    # and a keyframe waits at most 0.5 s for room in the keyframe queue (an upload session 5 s, the engine's default)
    assert live.system.keyframe_queue_wait_s == 0.5
    assert session_config(base, "upload", {}).system.keyframe_queue_wait_s == base.system.keyframe_queue_wait_s == 5.0
    live_sys = live.system.model_dump(exclude={"keyframe_queue_wait_s"})
    assert live_sys == base.system.model_dump(exclude={"keyframe_queue_wait_s"})
    assert live.model_dump(exclude={"tracking", "system"}) == base.model_dump(exclude={"tracking", "system"})
    asked = session_config(base, "live", {"tracking": {"classical": {"wait_for_ba": True}}})
    assert asked.tracking.classical.wait_for_ba is True
