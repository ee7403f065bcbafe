"""CUDA: the same network, matcher and frontend give the CPU answers on the GPU (skipped without CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mast3r_scene import tiny_net

from omgs_engine.config import OmgsConfig
from omgs_engine.datasets.synthetic import render_sequence
from omgs_engine.tracking import TrackStatus, make_frontend
from omgs_engine.tracking.mast3r.model import load_mast3r, save_mast3r_checkpoint

pytestmark = pytest.mark.cuda


def test_network_on_cuda_matches_cpu(tmp_path):
    p = tmp_path / "tiny.pth"
    save_mast3r_checkpoint(tiny_net(seed=5), p)
    x1, x2 = torch.rand(2, 3, 48, 64) * 2 - 1, torch.rand(2, 3, 48, 64) * 2 - 1
    with torch.no_grad():
        c1, c2 = load_mast3r(p)(x1, x2)
        g1, g2 = load_mast3r(p, "cuda")(x1.cuda(), x2.cuda())
    for a, b in ((c1, g1), (c2, g2)):
        assert torch.allclose(a.conf, b.conf.cpu(), rtol=1e-3, atol=1e-3)
        assert torch.allclose(a.desc, b.desc.cpu(), atol=1e-3)


def test_frontend_on_cuda(tmp_path):
    p = tmp_path / "plane.pth"
    save_mast3r_checkpoint(tiny_net(seed=3, plane_depth=2.0), p)
    frames = list(render_sequence(seed=2, frames=4, width=64, height=48))
    cfg = OmgsConfig().merged({"tracking": {"frontend": "mast3r", "mast3r": {
        "checkpoint": str(p), "image_size": 64, "match_refine_radius": 0, "keyframe_threshold": 1.01}}})
    fe = make_frontend(cfg, frames[0].intrinsics, device="cuda")
    res = [fe.track(f) for f in frames]
    assert res[0].status == TrackStatus.INITIALIZING
    assert all(r.status == TrackStatus.TRACKING and np.allclose(r.T_wc, np.eye(4), atol=1e-3) for r in res[1:])
    assert len(fe.keyframes()) == 4
