"""Evaluation: trajectory metrics (:mod:`.trajectory`: TUM IO, association, Umeyama, ATE, RPE), image metrics
(:mod:`.images`: PSNR, SSIM, LPIPS from local weights), segmentation metrics (:mod:`.segmentation`: mIoU, FWIoU, pixel
accuracy) and the ``omgs eval`` command (:mod:`.cli`). Submodules are imported on use (torch only for LPIPS).
"""
