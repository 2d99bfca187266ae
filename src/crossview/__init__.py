"""crossview: satellite MVS + ground video -> one geo-registered, textured 3D city model."""
__version__ = "0.1.0"
