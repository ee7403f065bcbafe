"""Image-quality metrics: PSNR, SSIM (scikit-image) and LPIPS (AlexNet, v0.1) from local weights only.

SSIM uses the settings of the 3DGS literature: an 11x11 Gaussian window with sigma 1.5, population covariances,
data range 1 (``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
use_sample_covariance=False)``), averaged over the RGB channels.

LPIPS (Zhang et al. 2018) is implemented here in plain torch (no torchvision): AlexNet's five conv/ReLU stages,
channel-normalised features, squared differences weighted by the learned 1x1 linear layers, spatially averaged and
summed. It loads from two local files in their official formats:

- ``alexnet-owt-7be5be79.pth`` (torchvision's ImageNet AlexNet state dict, keys ``features.{0,3,6,8,10}.weight/bias``),
- ``lpips_alex_v0.1.pth`` (the lpips package's ``weights/v0.1/alex.pth``, keys ``lin{0..4}.model.1.weight``).

:func:`load_lpips` returns ``(None, reason)`` when they are missing or malformed; reports then say
``"lpips": null, "lpips_unavailable": reason``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LPIPS_BACKBONE_FILE = "alexnet-owt-7be5be79.pth"
LPIPS_LINEAR_FILE = "lpips_alex_v0.1.pth"
# AlexNet conv layers tapped by LPIPS: (index in torchvision's ``features``, in, out, kernel, stride, padding)
ALEX_CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1), (8, 384, 256, 3, 1, 1),
              (10, 256, 256, 3, 1, 1))


def _check_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"need two [H, W, 3] images of the same shape, got {a.shape} and {b.shape}")
    if a.dtype == np.uint8 or b.dtype == np.uint8:
        raise ValueError("images must be float in [0, 1] (divide uint8 images by 255)")
    return a.astype(np.float64), b.astype(np.float64)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two float [0, 1] [H, W, 3] images (inf when identical)."""
    a, b = _check_pair(a, b)
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two float [0, 1] [H, W, 3] images (Gaussian 11x11, sigma 1.5; scikit-image)."""
    from skimage.metrics import structural_similarity

    a, b = _check_pair(a, b)
    return float(structural_similarity(a, b, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                       use_sample_covariance=False))


class Lpips:
    """LPIPS-AlexNet v0.1 in plain torch. Call with two float [0, 1] [H, W, 3] numpy images -> distance (lower = closer).
    """

    # input scaling of the lpips package (ImageNet statistics in [-1, 1] space)
    SHIFT = (-0.030, -0.088, -0.188)
    SCALE = (0.458, 0.448, 0.450)

    def __init__(self, backbone: dict, linear: dict, device: str = "cpu"):
        import torch

        self.device = torch.device(device)
        self.convs = []
        for idx, cin, cout, k, stride, pad in ALEX_CONVS:
            w = backbone[f"features.{idx}.weight"].float().to(self.device)
            bias = backbone[f"features.{idx}.bias"].float().to(self.device)
            if tuple(w.shape) != (cout, cin, k, k) or tuple(bias.shape) != (cout,):
                raise ValueError(f"features.{idx}: expected weight {(cout, cin, k, k)}, got {tuple(w.shape)}")
            self.convs.append((w, bias, stride, pad))
        self.lins = []
        for i, (_, _, cout, _, _, _) in enumerate(ALEX_CONVS):
            w = linear[f"lin{i}.model.1.weight"].float().to(self.device)
            if tuple(w.shape) != (1, cout, 1, 1):
                raise ValueError(f"lin{i}.model.1.weight: expected {(1, cout, 1, 1)}, got {tuple(w.shape)}")
            self.lins.append(w)
        self.shift = torch.tensor(self.SHIFT, device=self.device).view(1, 3, 1, 1)
        self.scale = torch.tensor(self.SCALE, device=self.device).view(1, 3, 1, 1)

    def features(self, x):
        """x [B, 3, H, W] in [-1, 1] -> the five ReLU outputs."""
        import torch.nn.functional as F

        x = (x - self.shift) / self.scale
        out = []
        for i, (w, b, stride, pad) in enumerate(self.convs):
            if i in (1, 2):  # torchvision AlexNet max-pools before conv 2 and conv 3
                x = F.max_pool2d(x, kernel_size=3, stride=2)
            x = F.relu(F.conv2d(x, w, b, stride=stride, padding=pad))
            out.append(x)
        return out

    def distance_tensor(self, x0, x1):
        """[B, 3, H, W] tensors in [-1, 1] -> [B] distances."""
        total = 0.0
        for f0, f1, w in zip(self.features(x0), self.features(x1), self.lins):
            n0 = f0 / (f0.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            n1 = f1 / (f1.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            d = ((n0 - n1) ** 2 * w.view(1, -1, 1, 1)).sum(dim=1)  # 1x1 conv without bias
            total = total + d.mean(dim=(1, 2))
        return total

    def __call__(self, a: np.ndarray, b: np.ndarray) -> float:
        import torch

        a, b = _check_pair(a, b)
        if min(a.shape[:2]) < 32:
            raise ValueError(f"LPIPS needs images of at least 32x32 pixels, got {a.shape[1]}x{a.shape[0]}")

        def to_t(x):
            return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))).float()[None].to(self.device) * 2 - 1

        with torch.no_grad():
            return float(self.distance_tensor(to_t(a), to_t(b))[0])


def load_lpips(weights_dir: str | Path | None, device: str = "cpu") -> tuple[Lpips | None, str | None]:
    """Load LPIPS from ``weights_dir`` (see module docstring for the files). -> (model, None) or (None, reason)."""
    if weights_dir is None:
        return None, "no weights folder configured"
    root = Path(weights_dir).expanduser()
    backbone_path, linear_path = root / LPIPS_BACKBONE_FILE, root / LPIPS_LINEAR_FILE
    for p in (backbone_path, linear_path):
        if not p.is_file():
            return None, f"{p} not found (omgs weights fetch lpips-alex / lpips-alex-backbone)"
    try:
        import torch

        backbone = torch.load(backbone_path, map_location="cpu", weights_only=True)
        linear = torch.load(linear_path, map_location="cpu", weights_only=True)
        return Lpips(backbone, linear, device=device), None
    except KeyError as exc:
        return None, f"LPIPS weights are missing the entry {exc}"
    except Exception as exc:  # a corrupt or foreign file: say so, never crash an evaluation report
        return None, f"cannot load LPIPS weights from {root}: {exc}"


# ------------------------------------------------------------------------------------------------------------------
# held-out scoring: one function for ``omgs run``, ``omgs eval --renders`` and the mapping bench


def undistortion_valid_mask(native, target=None, min_coverage: float = 0.999):
    """[H, W] bool of the pixels of the undistorted frame that the camera's sensor covers.

    ``native``: the camera as recorded (an :class:`omgs_engine.camera.Intrinsics` with its distortion); ``target``:
    the intrinsics of the frames as yielded (undistorted, maybe resized; default ``native.undistorted()``). The sensor
    is remapped exactly as the datasets remap images (OpenCV ``initUndistortRectifyMap``, bilinear, zero border), area-
    resized to ``target``, and a pixel is valid when at least ``min_coverage`` of it comes from the sensor (the
    border pixels half blended with the black fill are invalid too). Without distortion every pixel is valid.
    """
    from ..camera import Undistorter, resize_image

    tgt = target if target is not None else native.undistorted()
    if not native.has_distortion:
        return np.ones((tgt.height, tgt.width), bool)
    ones = np.full((native.height, native.width, 3), 255, np.uint8)
    cover = Undistorter(native)(ones, "linear").astype(np.float32)
    if (tgt.width, tgt.height) != (native.width, native.height):
        cover = resize_image(cover, tgt.width, tgt.height, "area")
    return cover[:, :, 0] >= 255.0 * min_coverage


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR over the pixels where ``mask`` [H, W] is true (same formula as :func:`psnr`)."""
    a, b = _check_pair(a, b)
    mask = np.asarray(mask, bool)
    if mask.shape != a.shape[:2] or not mask.any():
        raise ValueError(f"mask must be a non-empty [H, W] = {a.shape[:2]} bool array, got {mask.shape}")
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """SSIM as :func:`ssim`, its per-pixel map averaged over ``mask`` only (windows may reach past the mask)."""
    from skimage.metrics import structural_similarity

    a, b = _check_pair(a, b)
    mask = np.asarray(mask, bool)
    if mask.shape != a.shape[:2] or not mask.any():
        raise ValueError(f"mask must be a non-empty [H, W] = {a.shape[:2]} bool array, got {mask.shape}")
    _, smap = structural_similarity(a, b, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, full=True)
    return float(smap[mask].mean())


def score_view(render: np.ndarray, reference: np.ndarray, valid: np.ndarray | None = None,
               lpips: Lpips | None = None) -> dict:
    """Metrics of one rendered view against its reference (float [0, 1] [H, W, 3] images).

    Both protocols: ``psnr`` / ``ssim`` (/ ``lpips``) over the whole frame (the old protocol), ``psnr_valid`` /
    ``ssim_valid`` over the ``valid`` pixels only (what the undistorted frame covers; equal to the whole-frame figures
    when ``valid`` is None). LPIPS is over the whole frame with invalid pixels of the render set to the reference's.
    """
    out = {"psnr": psnr(render, reference), "ssim": ssim(render, reference)}
    if valid is None or bool(np.all(valid)):
        out["psnr_valid"], out["ssim_valid"] = out["psnr"], out["ssim"]
    else:
        out["psnr_valid"] = masked_psnr(render, reference, valid)
        out["ssim_valid"] = masked_ssim(render, reference, valid)
    if lpips is not None:
        out["lpips"] = lpips(render, reference)
        masked = render if valid is None else np.where(np.asarray(valid, bool)[..., None], render, reference)
        out["lpips_valid"] = lpips(masked, reference)
    return out


def summarise_views(per_view: list[dict]) -> dict:
    """Means of :func:`score_view` results (keys present in every view), ``views`` their count."""
    if not per_view:
        return {"views": 0}
    keys = [k for k in ("psnr", "ssim", "psnr_valid", "ssim_valid", "lpips", "lpips_valid")
            if all(k in v for v in per_view)]
    return {"views": len(per_view), **{k: float(np.mean([v[k] for v in per_view])) for k in keys}}
