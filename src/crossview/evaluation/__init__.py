"""Accuracy metrics against ground truth: DSM height errors on a common grid,
trajectory errors (ATE after Umeyama alignment, RPE), mesh precision / recall /
F-score at a distance threshold, PSNR and the registration RMSE.

Everything in `metrics` is a pure function of arrays (and affine transforms for
grids), so the evaluation never reads files itself: callers load rasters and
meshes through `crossview.io` and pass their contents in.
"""
