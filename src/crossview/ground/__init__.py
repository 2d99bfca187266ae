"""Ground-view monocular video reconstruction (seed 3.2, MetricSFM-like): ORB
tracking with a constant-velocity model, keyframes, self-calibrating bundle
adjustment (pycolmap), plane-sweep dense depth maps fused into a cloud with
per-point visibility."""
