"""Satellite multi-view stereo (seed 3.1): pair ranking, relative orientation, stereo, DSM fusion."""
