"""The map grows with the scene, not with time: a synthetic walk out and back along the same arc, through the whole
synchronous system (omgs_engine.bench.growth, the bench `omgs bench mapping --growth` runs at 1,000 frames)."""

from __future__ import annotations

from omgs_engine.bench.growth import revisit_growth
from omgs_engine.config import OmgsConfig

DATA = "synthetic:0?frames=80&size=128x96&path=revisit"
SMALL = ["semantics.enabled=false", "mapping.map_resolution=64", "mapping.iterations_per_keyframe=5",
         "mapping.final_iterations=0", "system.track_long_side=null"]


def _run(*extra: str) -> dict:
    from omgs_engine.config import apply_overrides

    return revisit_growth(DATA, apply_overrides(OmgsConfig(), SMALL + list(extra)), every=1000, heldout_every=10)


def test_the_second_pass_over_a_seen_room_hardly_grows_the_map():
    on = _run()
    off = _run("mapping.seed_unexplained=false")
    assert on["keyframe_growth"] > 1.3 and off["keyframe_growth"] > 1.3  # the way back makes keyframes in both
    assert on["growth"] <= 1.3, on  # ... but seeds little where the map already explains the view
    assert off["growth"] >= 1.4, off  # every keyframe seeding wherever it sees: the map grows with time
    assert on["first_pass"]["gaussians"] < 0.7 * off["first_pass"]["gaussians"]
    # the held-out views of the first pass are rendered as well after the second pass, and as well as without
    assert on["end"]["heldout"]["psnr"] >= on["first_pass"]["heldout"]["psnr"] - 0.5
    assert on["end"]["heldout"]["psnr"] >= off["end"]["heldout"]["psnr"] - 1.0
