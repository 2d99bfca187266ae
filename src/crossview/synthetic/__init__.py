"""The synthetic test world: a procedural city, its materials, and its renderings."""
