"""facesynth: new 3D views of faces at the cost of a 2D image warp (Masi et al., FG 2017)."""

__version__ = "0.1.0"
