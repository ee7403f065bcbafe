"""omgs engine: monocular Gaussian-splatting SLAM with open-vocabulary semantics (OpenMonoGS-SLAM). No HTTP here."""

__version__ = "0.1.0"
