"""Typed configuration tree for the engine.

Every knob of omgs lives here as a pydantic model whose defaults are the paper's values (OpenMonoGS-SLAM, Sec. 4 and
the implementation details). The same models validate per-session overrides arriving over HTTP, so unknown keys are
an error everywhere (``extra="forbid"``), never silently ignored.

Load from YAML with :func:`load_config`, apply ``a.b.c=value`` overrides with :func:`apply_overrides`, or merge a nested
dict with :meth:`OmgsConfig.merged`.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .choices import (
    Device,
    Encoder,
    Frontend,
    GraphColour,
    Renderer,
    ScaleLevelSpacing,
    ScaleMode,
    Segmenter,
)

DEFAULT_WEIGHTS_DIR = "~/.cache/omgs/weights"


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------------------------------------------------
# Tracking
# --------------------------------------------------------------------------------------------------------------------


class ClassicalTrackingConfig(_Cfg):
    """Classical monocular frontend (the CPU default; needs no learned weights)."""

    max_features: int = Field(400, ge=50, description="corners kept per frame")
    min_feature_distance: float = Field(10.0, gt=0, description="minimum pixel distance between detected corners")
    redetect_ratio: float = Field(0.7, gt=0, le=1, description="detect new corners when tracks < ratio * max_features")
    klt_window: int = Field(21, ge=5, description="pyramidal KLT window size in pixels")
    klt_levels: int = Field(3, ge=0, description="pyramid levels for KLT")
    klt_fb_threshold_px: float = Field(1.0, gt=0, description="forward-backward KLT agreement needed, pixels")
    rolling_shutter_readout_s: float = Field(0.0, ge=0, description="rolling-shutter read-out time, first to last row"
                                             ", seconds: each frame is resampled to the middle row's time with the "
                                             "previous frames' angular velocity (0 = global shutter, no correction)")
    init_min_parallax_deg: float = Field(1.5, gt=0, description="median triangulation angle needed to initialise")
    init_min_inliers: int = Field(60, ge=8)
    init_ransac_px: float = Field(1.0, gt=0, description="essential-matrix RANSAC threshold, pixels")
    init_consistency_cos: float = Field(0.95, ge=-1, le=1, description="two consecutive two-view solutions must agree "
                                        "on the translation direction this well")
    init_reset_ratio: float = Field(0.3, ge=0, le=1, description="restart the init pair when fewer of the reference's "
                                    "tracks survive")
    init_rotation_only_px: float = Field(0.5, ge=0, description="a pair whose median de-rotated flow (what the "
                                         "rotation-only model of reference and current frame leaves unexplained, "
                                         "in pixels) is below this is a pure rotation: no two-view solution is "
                                         "tried and the reference is kept. Tracking noise: 0.1-0.45 px over the first "
                                         "6.6 degrees of a synthetic pure rotation at 160x120 (the tracks drift as "
                                         "the rotation grows); TUM fr1/rpy at 320x240 stays above it but for a few "
                                         "frames of slow turns (0 = off)")
    init_rotation_reference_deg: float = Field(0.0, ge=0, description="while the pair is a pure rotation, the "
                                               "reference moves to the current frame once the camera turned this "
                                               "far (degrees), so that the coming baseline is measured on fresh "
                                               "tracks (0 = off: the reference is kept while the camera only "
                                               "rotates). 5 degrees made a synthetic 18-degree rotation followed by "
                                               "a translation (320x240) initialise with 0.3 instead of 2.7 degrees of "
                                               "rotation error, but not in other such clips, and delayed a slowly "
                                               "turning TUM fr1/rpy clip (frames 90-149: 32 frames instead of 22), so "
                                               "it is off")
    init_reset_keeps_baseline: bool = Field(False, description="when the reference lost too many tracks, the new "
                                            "one is the earliest buffered frame that still shares enough (the "
                                            "baseline gathered is kept), not the current frame. Measured on TUM "
                                            "fr1/rpy: its 60-frame clips initialised sooner (45 of 60 frames tracked "
                                            "on average instead of 40, 24 clips) but the whole clip at 320x240 "
                                            "initialised after 32 frames instead of 25 and scored 2.94 instead of "
                                            "2.09 cm ATE, so it is off")
    init_accept_before_reset: bool = Field(True, description="on the frame a reference is given up, a two-view "
                                           "solution that passes the parallax test is taken without a second "
                                           "agreeing one (none can come against that reference). Chosen on TUM "
                                           "fr1/rpy: its 60-frame clips (6 starts x 4 intrinsics variants) tracked "
                                           "40 of 60 frames on average instead of 35, ATE unchanged, and the whole "
                                           "clip initialises as before at 640x480 and 320x240")
    init_backward_keyframe: bool = Field(False, description="at initialisation, the earliest frame before the pair that "
                                         "triangulates enough new points with the reference becomes a keyframe too")
    pnp_reprojection_px: float = Field(2.0, gt=0, description="RANSAC threshold of PnP in pixels")
    min_tracked_points: int = Field(15, ge=6, description="below this many PnP inliers the frame is lost")
    hybrid_min_points: int = Field(6, ge=3, description="map-point inliers a hybrid (points + rays) pose needs")
    hybrid_min_directions: int = Field(30, ge=0, description="tracked rays without a point a hybrid pose needs")
    hybrid_direction_weight: float = Field(0.3, gt=0, description="weight of a ray against a map point")
    reacquire_below: int = Field(80, ge=0, description="search the local map by projection when fewer points are tracked")
    device_init_baseline_m: float = Field(0.02, gt=0, description="with device poses: initialise as soon as the device "
                                          "moved this far from the reference frame (metres), with the lower parallax "
                                          "below and no wait for a second agreeing solution")
    device_init_min_parallax_deg: float = Field(0.5, gt=0, description="median triangulation angle that suffices "
                                                "once the device baseline is reached")
    device_init_noise_sigmas: float = Field(3.0, ge=0, description="the device baseline must also exceed this many "
                                            "standard deviations of its own noise (the device's position noise "
                                            "estimated from the second differences of its track): a baseline a noisy "
                                            "device only appears to have is not one. 0: the baseline alone decides")
    reacquire_keyframes: int = Field(3, ge=1, description="keyframes (closest viewing direction) searched")
    reacquire_radius_px: float = Field(8.0, gt=0, description="a reacquired point must lie this close to its projection")
    keyframe_min_tracked_ratio: float = Field(0.6, gt=0, le=1, description="new keyframe when tracked/ref falls below")
    keyframe_min_parallax_deg: float = Field(3.0, gt=0, description="new keyframe when the baseline subtends this")
    keyframe_max_interval: int = Field(20, ge=1, description="a keyframe at least every N frames whose view no "
                                       "keyframe covers (below)")
    keyframe_revisit_angle_deg: float = Field(5.0, ge=0, description="a keyframe covers the frame when its baseline "
                                              "subtends less than keyframe_min_parallax_deg and its viewing direction "
                                              "is within this angle: the parallax and interval rules then make no "
                                              "new keyframe, so a camera that revisits a place or stands still adds "
                                              "none (0 = off: only the last keyframe is compared). 5 is the parallax "
                                              "threshold's order; 10 changed a keyframe of the TUM fr1/rpy clip and "
                                              "its ATE (1.85 -> 1.98 cm), 5 leaves that clip unchanged")
    triangulation_min_parallax_deg: float = Field(1.0, gt=0, description="new map points need this ray angle")
    triangulation_max_err_px: float = Field(2.0, gt=0)
    ba_window: int = Field(8, ge=2, description="keyframes in the local bundle adjustment")
    ba_iterations: int = Field(10, ge=1)
    wide_ba_every: int = Field(0, ge=0, description="every N keyframes the BA window widens (0 = never)")
    wide_ba_window: int = Field(30, ge=2, description="keyframes in the widened BA")
    ba_outlier_px: float = Field(4.0, gt=0, description="observations beyond this after BA are removed")
    ba_fix_two: bool = Field(True, description="hold the two oldest window keyframes when nothing outside anchors it")
    huber_px: float = Field(2.0, gt=0, description="robust loss scale of bundle adjustment, pixels")
    orb_features: int = Field(800, ge=50, description="ORB features per keyframe / relocalisation query")
    orb_association_px: float = Field(2.0, gt=0, description="ORB keypoint to map-point observation distance")
    reloc_keyframes: int = Field(4, ge=1, description="keyframes (closest viewing direction) tried per relocalisation")
    reloc_every: int = Field(2, ge=1, description="while lost, try relocalising every N frames")
    blas_threads: int = Field(1, ge=0, description="BLAS threads while tracking (small matrices); 0 = leave as is")
    background_keyframes: bool = Field(True, description="bundle adjustment, ORB descriptors and the dense pointmap of "
                                       "a new keyframe run in a background thread, off the tracking path (applied at the"
                                       " next frame; same results as False)")
    wait_for_ba: bool = Field(True, description="with background_keyframes: the frame after a keyframe waits for its "
                              "bundle adjustment (deterministic); False applies it at the first frame after it finished "
                              "(lower latency when the cores are busy; the next keyframe always waits)")
    final_refinement: bool = Field(True, description="at the end of a stream (flush / finish): bundle adjustment over "
                                   "all keyframes, then every tracked frame re-solved against the adjusted points")
    final_ba_iterations: int = Field(20, ge=1)
    dense: bool = Field(True, description="dense pointmaps by plane-sweep stereo between keyframes")
    dense_depth_planes: int = Field(48, ge=8)
    dense_downscale: int = Field(2, ge=1, description="dense stereo runs at 1/N resolution (at least)")
    dense_max_side: int = Field(160, ge=16, description="dense stereo runs with its long side at most this many "
                                "pixels (a larger factor than dense_downscale where the frames are bigger)")
    dense_max_angle_deg: float = Field(25.0, gt=0, description="stereo neighbours view within this angle")
    dense_min_baseline_deg: float = Field(1.0, gt=0, description="stereo neighbours' baseline subtends at least this")


class Mast3rTrackingConfig(_Cfg):
    """The paper's tracking path (MASt3R-SLAM); needs the MASt3R checkpoint and, for speed, a GPU.

    Defaults are MASt3R-SLAM's (config/base.yaml): matching, tracking (sigma_ray 0.003, sigma_dist 10, Q > 1.5,
    Huber 1.345), the global optimisation over keyframes and relocalisation.
    """

    checkpoint: str | None = Field(None, description="path to MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth; "
                                   "relative paths are resolved against the weights folder")
    image_size: int = Field(512, ge=32, description="long side of the network input (512, or 224 for a square centre "
                            "crop); the official weights are trained at 512; smaller multiples of 16 are for tests")
    calibrated: bool = Field(True, description="use the known intrinsics: points are constrained to the calibrated "
                             "pixel rays (MASt3R-SLAM's calibrated mode)")
    match_iterations: int = Field(10, ge=1, description="iterative projective matching steps")
    match_refine_radius: int = Field(3, ge=0, description="descriptor refinement window radius, pixels")
    match_dilation_max: int = Field(5, ge=1, description="descriptor refinement starts at this dilation, down to 1")
    match_max_dist: float = Field(0.1, gt=0, description="3D distance beyond which a match is rejected")
    min_match_conf: float = Field(1.5, description="matches need Q > this")
    min_point_conf: float = Field(0.0, description="matches need the average pointmap confidence C > this")
    min_valid_fraction: float = Field(0.05, description="under this fraction of valid matches: lost")
    keyframe_threshold: float = Field(0.333, description="new keyframe when min(match, unique fraction) < this")
    huber: float = Field(1.345, gt=0)
    sigma_ray: float = Field(0.003, gt=0, description="ray residual standard deviation")
    sigma_dist: float = Field(10.0, gt=0, description="distance residual standard deviation")
    gn_iterations: int = Field(50, ge=1, description="tracking Gauss-Newton iterations (at most)")
    use_distance_residual: bool = True
    retrieval_checkpoint: str | None = Field(None, description="reserved for the MASt3R retrieval model; not supported "
                                             "yet, retrieval uses pooled encoder features")
    loop_candidates: int = Field(3, ge=0, description="retrieved loop candidates per new keyframe")
    loop_min_similarity: float = Field(0.5, description="cosine similarity of pooled features for a loop candidate")
    backend_min_match_fraction: float = Field(0.1, ge=0, le=1, description="a loop edge needs this match fraction")
    backend_iterations: int = Field(10, ge=1)
    reloc_min_match_fraction: float = Field(0.3, ge=0, le=1, description="relocalisation needs this match fraction")

    @model_validator(mode="after")
    def _check_mast3r(self) -> "Mast3rTrackingConfig":
        if self.image_size != 224 and self.image_size % 16:
            raise ValueError(f"tracking.mast3r.image_size must be 224 or a multiple of 16, got {self.image_size}")
        if self.retrieval_checkpoint is not None:
            raise ValueError("tracking.mast3r.retrieval_checkpoint is not supported yet; leave it unset "
                             "(retrieval uses the network's pooled encoder features)")
        return self


class TrackingConfig(_Cfg):
    frontend: Frontend = "classical"
    classical: ClassicalTrackingConfig = ClassicalTrackingConfig()
    mast3r: Mast3rTrackingConfig = Mast3rTrackingConfig()


# --------------------------------------------------------------------------------------------------------------------
# Mapping
# --------------------------------------------------------------------------------------------------------------------


class DensifyConfig(_Cfg):
    """3DGS adaptive density control (for sparse initialisations; off on the MASt3R path, as in the paper)."""

    enabled: bool | None = Field(None, description="None: on for the classical frontend, off for MASt3R")
    interval: int = Field(100, ge=1, description="iterations between density control steps")
    grad_threshold: float = Field(0.0002, gt=0, description="view-space positional gradient threshold")
    percent_dense: float = Field(0.01, gt=0, description="clone below / split above this fraction of scene extent")
    max_gaussians: int = Field(300_000, ge=1000)
    recent_only: bool = Field(True, description="while frames stream, only the Gaussians of the mapping window's "
                              "recent keyframes (mapping.window_keyframes) are cloned or split: density control "
                              "refines what was just added, so the map does not grow with time where no keyframe is "
                              "new (a revisit); the final refinement densifies every keyframe's")


class MappingConfig(_Cfg):
    renderer: Renderer = Field("auto", description="auto: gsplat on CUDA, torch otherwise")
    device: Device = "auto"
    map_resolution: int = Field(160, ge=32, description="long side of images used for mapping (CPU default); "
                                "the GPU path uses the tracking resolution")
    iterations_per_keyframe: int = Field(30, ge=0)
    mapping_frame_every: int = Field(10, ge=1, description="a mapping frame every N frames when no keyframe was made")
    window_keyframes: int = Field(8, ge=1, description="recent keyframes in each mapping window")
    random_past_keyframes: int = Field(2, ge=0)
    final_iterations: int = Field(300, ge=0, description="final refinement over all keyframes (paper: 30k on a GPU)")
    final_seconds: float | None = Field(60.0, gt=0, description="time budget of the final refinement in seconds: "
                                        "it stops after final_iterations or this, whichever comes first (None: "
                                        "iterations alone); bounds the wait after a short clip's stream on a CPU. "
                                        "Runs that compare maps across machines set it to null")
    ssim_lambda: float = Field(0.2, ge=0, le=1, description="l in L_rgb = (1-l) L1 + l (1 - SSIM), in [0, 1]")
    isotropic_weight: float = Field(10.0, ge=0, description="isotropic-scale regulariser weight (0 disables)")
    exposure_compensation: bool = Field(True, description="learn exp(a) c + b per training view; the first "
                                        "keyframe has none and fixes the colour gauge of the map")
    fill_holes: bool = Field(True, description="interpolate depth into pointmap pixels without a point (push-pull, "
                             "low confidence) so sparse pointmaps cover whole surfaces; dense MASt3R pointmaps have "
                             "no holes to fill")
    fill_max_hole_px: float = Field(160.0, gt=0, description="pixels farther than this (at 320 px width) from a real "
                                    "point stay empty")
    mask_no_data: bool = Field(True, description="pixels without camera data (the black fill undistortion leaves "
                               "around a frame, found as black regions touching the image border) seed no Gaussians "
                               "and are left out of the photometric loss; without it the map learned black borders "
                               "that other views then saw inside the frame")
    seed_unexplained: bool = Field(True, description="a new keyframe seeds Gaussians only where the map does not "
                                   "already explain its view (renders transparent there, or its surface lies behind "
                                   "the new point): the map grows with the scene, not with time. Off: every keyframe "
                                   "seeds one Gaussian per map pixel wherever it sees")
    seed_alpha: float = Field(0.5, gt=0, le=1, description="a pixel the map renders at least this opaque is "
                              "explained (SplaTAM's silhouette threshold)")
    seed_depth_margin: float = Field(0.1, ge=0, description="a new point more than this fraction of its depth in "
                                     "front of the map's surface is not explained")
    seed_color_error: float = Field(0.0, ge=0, le=1, description="> 0: a pixel whose rendered colour is off the new "
                                    "image's by more than this (mean absolute error per channel in [0, 1], after a "
                                    "gain and offset fitted over the view take the exposure change out) is not "
                                    "explained either, so blurred or misplaced detail gets fresh Gaussians; 0: "
                                    "geometry alone decides. Opt-in: at 0.08 (the one value tried, on the 200 TUM "
                                    "fr1/rpy frames) it kept the SSIM of seeding everywhere with 38 % fewer Gaussians, "
                                    "but aliased synthetic frames then grew the map 1.9x on a revisit "
                                    "(docs/notes/2026-12-19-map-fidelity.md)")
    max_gaussians: int = Field(1_000_000, ge=0, description="map budget: after an insertion beyond it the least "
                               "opaque Gaussians are dropped (never the new keyframe's), so a long session's memory "
                               "stays bounded (about 0.5 KB per Gaussian with its optimiser state on CPU); 0: no "
                               "budget. Density control stops cloning at densify.max_gaussians")
    confidence_threshold: float = Field(0.0, ge=0, description="pointmap pixels with confidence <= this are dropped")
    voxel_size: float = Field(0.0, ge=0, description="de-duplication voxel; 0 = from pixel footprint")
    pixel_stride: int = Field(1, ge=1, description="keep one pointmap pixel in stride x stride (at least the "
                              "tracking-to-map resolution ratio, so one Gaussian per map pixel)")
    init_opacity: float = Field(0.5, gt=0, lt=1, description="opacity of new Gaussians, in (0, 1). 0.5 (3DGS seeds "
                                "0.1): on the 200 TUM fr1/rpy frames (the one real clip here, chosen there) held-out "
                                "PSNR +0.6 dB and SSIM +0.04 over 0.9, the renders far less speckled; -0.2 dB on the "
                                "antialiased synthetic scene (docs/notes/2026-12-20-seed-opacity.md)")
    init_scale: float = Field(0.5, gt=0, description="initial Gaussian scale in pixel footprints (depth / focal), "
                              "> 0; chosen on the synthetic scene and the 200 TUM frames")
    prune_opacity: float = Field(0.005, ge=0, le=1)
    prune_screen_fraction: float = Field(0.1, gt=0, description="prune Gaussians larger than this fraction of the view")
    prune_interval: int = Field(50, ge=1, description="mapping iterations between pruning passes")
    lr_means: float = 0.00016
    lr_quats: float = 0.001
    lr_scales: float = 0.005
    lr_opacities: float = 0.05
    lr_colors: float = Field(0.01, description="3DGS uses 0.0025 over 30k iterations; CPU budgets are far smaller")
    lr_features: float = Field(0.01, description="3DGS-style 0.0025 is too slow for CPU iteration budgets")
    lr_exposure: float = 0.001
    lr_pose: float = Field(0.0, ge=0, description="pose refinement: Adam learning rate of each training view's se(3) "
                           "correction (rotation in radians, translation in units of the first keyframe's median "
                           "depth), fitted by the photometric loss as in MonoGS; the first keyframe is fixed (the "
                           "gauge). The frontend's poses are kept; the correction lives in the map's views only, so "
                           "held-out views keep their tracked poses. 0 (default) turns it off: at 0.002 (about "
                           "MonoGS's 0.003 rad / 0.001 m) it cost 0.5 dB held-out on the TUM fr1 ladder and gained "
                           "0.07 dB with GT poses (docs/notes/2026-12-19-map-fidelity.md)")
    densify: DensifyConfig = DensifyConfig()


# --------------------------------------------------------------------------------------------------------------------
# Semantics
# --------------------------------------------------------------------------------------------------------------------


class SemanticsConfig(_Cfg):
    enabled: bool = True
    feature_dim: int = Field(16, ge=2, le=256, description="d: per-Gaussian semantic feature")
    scale_levels: int = Field(4, ge=1, description="S")
    scale_level_spacing: ScaleLevelSpacing = Field("quantile", description="where the S levels sit on the "
                                                   "scale axis: quantile = quantiles of all mask sizes at "
                                                   "(k + 1/2)/S; log = centres of S equal bins in log size "
                                                   "between the smallest and the largest mask size "
                                                   "(semantics/scales.py)")
    sample_pixels: int = Field(2000, ge=16, description="|P|")
    weight_rgb: float = Field(1.0, ge=0)
    weight_corr: float = Field(0.05, ge=0)
    weight_lang: float = Field(0.05, ge=0)
    segmenter: Segmenter = Field("graph", description="graph: CPU multi-scale stand-in for SAM; graph_depth: "
                                 "the same with the keyframe's depth joining superpixels into surfaces and "
                                 "objects")
    graph_colour: GraphColour = Field("lab", description="colour the graph segmenters work on: Lab, or rg "
                                      "chromaticity (invariant to shading and to a texture's lightness; opt-in, "
                                      "see docs/notes/2026-12-19-segmenter-stand-ins.md)")
    sam_path: str | None = Field(None, description="local folder of a transformers SAM model")
    sam_points_per_side: int = Field(32, ge=1)
    sam_pred_iou_thresh: float = 0.88
    sam_stability_thresh: float = 0.95
    encoder: Encoder = Field("none", description="image-text model; none disables text queries")
    encoder_path: str | None = Field(None, description="local folder of a transformers CLIP / SigLIP model")
    memory_tau: float = Field(0.9, gt=-1, le=1, description="tau_m: append when cos to every entry is below")
    memory_max: int = Field(4096, ge=1, description="bank size bound; see MemoryBank for the eviction policy")
    readout_temperature: float = Field(1.0, gt=0, description="T > 0 of softmax((W_proj F) M^T / T) M; 1 = the "
                                       "paper's form")
    relevancy_negatives: list[str] = ["object", "things", "stuff", "texture"]
    relevancy_threshold: float = Field(0.5, ge=0, le=1, description="text mask / 3D selection: margin of relevancy "
                                       "over 0.5, as a fraction of the best element's margin (semantics/query.py)")
    # ablations (Table 5 of the paper)
    use_contrastive: bool = True
    use_regression: bool = True
    use_memory: bool = True
    scale_mode: ScaleMode = "multi"
    scale_gates: bool = Field(True, description="Corr_f(s) on g_s * F with a learned soft channel gate per scale level "
                              "(SAGA's form, so that a point query at a level compares what that level trained); "
                              "off: the paper's Corr_f = <F_p1, F_p2>, the same feature at every level "
                              "(semantics/contrastive.py)")
    scale_gate_prior: float = Field(2.0, ge=0, description="initial gate logits: +a on each level's own block of "
                                    "~d/S channels, -a elsewhere (sigmoid 0.88 / 0.12 at a = 2)")
    scale_gate_learned: bool = Field(True, description="False: the gates stay at their prior, a fixed soft channel "
                                     "partition per level (a diagnostic)")
    closed_set_classes: int = Field(0, ge=0, description="> 0 adds a closed-set cross-entropy head on GT labels")
    weight_closed_set: float = Field(0.05, ge=0, description="weight of the closed-set cross-entropy")
    head_lr: float = Field(0.05, gt=0, description="Adam lr of W_proj (and the closed-set head, the scale gates)")
    graph_max_side: int = Field(160, ge=32, description="the graph segmenter runs at most at this long side")
    point_query_thresholds: tuple[float, float] = Field((0.9, 0.6), description="cosine threshold of a point query "
                                                       "at the finest and the coarsest scale level")


# --------------------------------------------------------------------------------------------------------------------
# System
# --------------------------------------------------------------------------------------------------------------------


class DevicePriorConfig(_Cfg):
    """Device pose priors (a phone's or headset's own tracking, sent with the frames): how they are used."""

    enabled: bool = Field(True, description="use device poses when frames carry them (False: ignore them)")
    window: int = Field(300, ge=8, description="frame pairs the online Sim(3) is fitted on (the device's drift is "
                        "followed over this window; a monocular map's scale is a slow quantity, so it is long)")
    smooth: int = Field(15, ge=1, description="the answered poses take the mean residual of this many nearest frame "
                        "pairs (the device corrects the frontend's slow drift, the frontend the device's noise)")
    min_pairs: int = Field(8, ge=3, description="pairs before poses are answered in the device's world")
    max_scale_rel_std: float = Field(0.05, gt=0, description="relative standard error of the scale under which the "
                                     "alignment counts as established")
    max_speed_mps: float = Field(5.0, gt=0, description="a device pose implying a faster move than this from the "
                                 "previous accepted one is a wild jump (rejected)")
    max_turn_dps: float = Field(1000.0, gt=0, description="the same for the turn rate, degrees per second")
    max_gravity_change_deg: float = Field(10.0, gt=0, description="a device's world keeps its gravity: a frame's "
                                          "gravity further than this from the session's is ignored (its device pose "
                                          "is still used) and counted")


class SystemConfig(_Cfg):
    mapping_queue: int = Field(8, ge=1, description="bounded queue of mapping jobs; see SlamSystem for the policy")
    keyframe_queue: int = Field(16, ge=1, description="keyframes waiting for map insertion before tracking waits "
                                "for the insertion thread (keyframes are never dropped: this bounds the memory they "
                                "hold when mapping falls behind); see SlamSystem for the policy")
    keyframe_queue_wait_s: float = Field(5.0, ge=0, description="the longest a frame waits for room in the keyframe "
                                         "queue; past it the keyframe is queued anyway and counted "
                                         "(backpressure.keyframe_overflows in the status)")
    semantic_queue: int = Field(64, ge=1, description="bounded queue of keyframes awaiting segmentation/encoding")
    threads: int = Field(0, ge=0, description="torch intra-op threads; 0 = leave as is")
    worker_nice: int = Field(10, ge=0, le=19, description="the map optimisation and semantic worker threads run this "
                             "much nicer than the process (Linux, per thread), so tracking wins the cores; 0 = same "
                             "priority")
    insert_nice: int = Field(0, ge=0, le=19, description="the same for what a keyframe needs to enter the map: the "
                             "classical frontend's pointmap thread and the map insertion thread. 0 (the process "
                             "priority): a keyframe's Gaussians are in the map within a second on busy cores, while "
                             "optimisation waits (at worker_nice 10 they waited for the stream's end)")
    track_long_side: int | None = Field(320, ge=32, description="classical frontend: frames are downscaled to this "
                                        "long side before tracking (None keeps the input size); the MASt3R frontend "
                                        "resizes to its own network input")
    synchronous: bool = Field(False, description="run mapping and semantics inline after each frame instead of in "
                              "background threads (deterministic; for evaluation and tests)")
    heldout_every: int = Field(8, ge=1, description="offline runs: every N-th non-keyframe frame is a held-out view")
    heldout_registration: int = Field(0, ge=0, description="offline runs: photometric registration iterations of "
                                      "each held-out view's pose against the final map before it is rendered (the "
                                      "frame's image fits its pose only, never the map; as MonoGS renders frames at "
                                      "poses tracked against its map). 0: render at the tracked pose. metrics.json "
                                      "gives the tracked-pose figures beside the registered ones")
    device_prior: DevicePriorConfig = DevicePriorConfig()
    provisional_poses: bool = Field(True, description="while the frontend initialises, answer a provisional "
                                    "rotation-only pose (flagged provisional) instead of none")
    estimate_focal: bool = Field(False, description="the frames' intrinsics are a guess (an uncalibrated camera): "
                                 "estimate the focal length from the first focal_frames frames (square pixels, "
                                 "principal point at the centre) before tracking starts")
    focal_frames: int = Field(30, ge=5, description="frames buffered for the focal-length estimate")
    focal_max_rel_std: float = Field(0.1, gt=0, description="an estimate less certain than this (relative standard "
                                     "error) is not used: the given intrinsics stay (reported as a fallback)")
    focal_refine: bool = Field(True, description="with an estimated focal length, the classical frontend's bundle "
                               "adjustments refine it: local ones by small steps (half the PnP gate at the image "
                               "corner), the final one under the estimate's loose prior; the status reports it")
    focal_prior_rel_std: float = Field(0.1, gt=0, description="the prior's standard deviation relative to the "
                                       "estimate (at least the estimate's own standard error, which on real frames "
                                       "understates its error: 0.7 % against a 6.5 % error on the TUM fr1/rpy "
                                       "clip); loose, so that the adjustments decide")
    focal_principal_sigma_px: float | None = Field(None, gt=0, description="with focal_refine: also refine the "
                                                   "principal point, under a prior at the image centre with this "
                                                   "standard deviation (pixels); None holds it at the centre. Off: "
                                                   "on the TUM fr1/rpy clip it moved the wrong way (8 px: ATE "
                                                   "better, 16 px: worse than holding it)")


class OmgsConfig(_Cfg):
    """The whole engine configuration. Defaults are the paper's values on the CPU default backends."""

    weights_dir: str | None = Field(None, description="folder where model weights are looked for; None: env "
                                    "OMGS_WEIGHTS_DIR, else ~/.cache/omgs/weights")
    seed: int = 0
    tracking: TrackingConfig = TrackingConfig()
    mapping: MappingConfig = MappingConfig()
    semantics: SemanticsConfig = SemanticsConfig()
    system: SystemConfig = SystemConfig()

    @model_validator(mode="after")
    def _check(self) -> "OmgsConfig":
        if self.semantics.encoder != "none" and not self.semantics.encoder_path:
            raise ValueError(f"semantics.encoder={self.semantics.encoder!r} needs semantics.encoder_path")
        if self.semantics.segmenter == "sam" and not self.semantics.sam_path:
            raise ValueError("semantics.segmenter='sam' needs semantics.sam_path")
        if self.tracking.frontend == "mast3r" and not self.tracking.mast3r.checkpoint:
            raise ValueError("tracking.frontend='mast3r' needs tracking.mast3r.checkpoint (the MASt3R .pth file); "
                             "see `omgs weights`")
        return self

    def merged(self, overrides: dict[str, Any]) -> "OmgsConfig":
        """A new config with a nested dict of overrides applied (validated, unknown keys rejected)."""
        base = self.model_dump()
        _deep_merge(base, overrides)
        return OmgsConfig.model_validate(base)

    def resolve_weight(self, path: str | None) -> Path | None:
        """Resolve a weight path: absolute as is, relative against :meth:`weights_root`."""
        if path is None:
            return None
        p = Path(path).expanduser()
        return p if p.is_absolute() else self.weights_root() / p

    def weights_root(self) -> Path:
        """The weights folder: ``weights_dir`` when set, else env ``OMGS_WEIGHTS_DIR``, else ~/.cache/omgs/weights."""
        if self.weights_dir:
            return Path(self.weights_dir).expanduser()
        return Path(os.environ.get("OMGS_WEIGHTS_DIR") or DEFAULT_WEIGHTS_DIR).expanduser()


def format_validation_errors(errors, drop_body: bool = False) -> str:
    """pydantic / FastAPI error dicts -> one line ``key.path: problem; ...`` (``drop_body``: FastAPI's leading
    ``body`` left out of the path). Without the dump of the whole input that a ValidationError's str() appends."""
    parts = []
    for e in errors:
        loc = tuple(e.get("loc", ()))
        if drop_body and len(loc) > 1 and loc[0] == "body":
            loc = loc[1:]
        where = ".".join(str(p) for p in loc)
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{where}: {msg}" if where else msg)
    return "; ".join(parts)


def validation_problems(exc: BaseException) -> str | None:
    """A pydantic ValidationError as one line (:func:`format_validation_errors`); None for any other exception."""
    from pydantic import ValidationError

    return format_validation_errors(exc.errors()) if isinstance(exc, ValidationError) else None


def _deep_merge(base: dict, over: dict, prefix: str = "") -> None:
    if not isinstance(over, dict):
        raise ValueError(f"config overrides must be a mapping, got {type(over).__name__}")
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_merge(base[key], value, prefix + key + ".")
        else:
            base[key] = copy.deepcopy(value)


def parse_override(item: str) -> dict[str, Any]:
    """``"mapping.final_iterations=100"`` -> ``{"mapping": {"final_iterations": 100}}`` (value parsed as YAML)."""
    if "=" not in item:
        raise ValueError(f"override {item!r} must look like key.sub=value")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ValueError(f"override {item!r} has an empty key")
    value: Any = yaml.safe_load(raw) if raw.strip() else ""
    out: dict[str, Any] = {}
    cur = out
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def apply_overrides(cfg: OmgsConfig, items: list[str]) -> OmgsConfig:
    merged: dict[str, Any] = {}
    for item in items:
        _deep_merge(merged, parse_override(item))
    return cfg.merged(merged) if merged else cfg


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> OmgsConfig:
    """Load a YAML config (or the defaults when ``path`` is None) and apply ``key=value`` overrides."""
    cfg = OmgsConfig()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file not found: {p}")
        data = yaml.safe_load(p.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"config file {p} must hold a mapping at the top level")
        cfg = OmgsConfig.model_validate(data)
    return apply_overrides(cfg, overrides or [])
