# Engine config of the GPU image (OMGS_ENGINE_CONFIG): the paper path on CUDA.
#
# As it stands this file runs gsplat on CUDA with the CPU stand-ins for the learned models (the classical frontend
# for MASt3R, the graph segmenter for SAM, no image-text model for CLIP), so it is valid on a machine with no weights.
# The image does not use it as is: at start, `python scripts/gpu_engine_config.py` looks in the weights folder
# (OMGS_WEIGHTS_DIR, /weights in the image) and adds each paper model that is mounted there, in this order of
# preference (the paper's first):
#   geometry    mast3r        MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth  (else: classical, CPU stand-in)
#   masks       sam-vit-huge, sam-vit-base                                          (else: graph, CPU stand-in)
#   image-text  clip-vit-b16, siglip-b16                                            (else: none, no text queries)
# It writes the result (with the stand-ins named in its header) and the server starts from that file.
# `omgs weights` lists the files each model needs; `omgs weights fetch NAME` downloads one (needs internet).
mapping:
  renderer: gsplat
  device: cuda
  map_resolution: 640  # the GPU path maps at the tracking resolution (the CPU default is 160)
system:
  track_long_side: 640  # classical stand-in: track TUM / phone frames at 640 px (the CPU default is 320)
