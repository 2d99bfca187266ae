"""Texture mapping (seed 3.4.2; Waechter et al. 2014): ground frames and the orthophoto as views."""
