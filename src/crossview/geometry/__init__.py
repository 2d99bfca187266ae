"""Camera models and transforms, one module each.

Image coordinates everywhere in crossview: (col, row) = (x, y) with the centre
of the top-left pixel at (0, 0), as OpenCV and the RPC00B standard define them.
COLMAP puts that centre at (0.5, 0.5); the conversion lives in `pinhole.py`
and nowhere else. GDAL's geotransforms put the top-left pixel *corner* at (0, 0);
rasters go through `crossview.io.raster`, which says so where it matters.
"""
