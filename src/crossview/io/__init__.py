"""File formats, one module each. Every writer goes through `atomic` so an
interrupted run never leaves a truncated file under its final name."""
import warnings

# Level-1 satellite images carry RPCs, not a geotransform; GDAL's warning about it
# would be noise on every read (and would break the one-line error contract).
warnings.filterwarnings("ignore", message="Dataset has no geotransform")
warnings.filterwarnings("ignore", message="The given matrix is equal to Affine.identity")
