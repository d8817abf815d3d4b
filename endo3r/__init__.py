"""Endo3R: online 3D reconstruction of surgical scenes from monocular endoscopic video."""

__version__ = "0.1.0"
