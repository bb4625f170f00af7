"""hcdata: render, annotate and pack semantic 3D-human training data."""
__version__ = "0.1.0"
