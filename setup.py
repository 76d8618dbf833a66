"""Builds the optional C extension facesynth.render._kernels (fused cubic sampling with AVX2 + FMA
and an AVX-512 variant chosen at run time, pose refinement, soft symmetry, input preparation, occlusion fill, the crown's layout, stretched rows; one
source per kernel in facesynth/render/kernels/); everything else is in pyproject.toml. Without a C
compiler the install goes on and facesynth uses numpy and OpenCV instead."""

from setuptools import Extension, setup

KERNELS = ["module", "sampling", "pose", "symmetry", "border_mask", "smooth_pad", "occlusion", "reach", "rows"]

setup(ext_modules=[Extension("facesynth.render._kernels", [f"facesynth/render/kernels/{k}.c" for k in KERNELS],
                             depends=["facesynth/render/kernels/kernels.h"],
                             extra_compile_args=["-O3", "-fno-math-errno", "-fno-trapping-math"], optional=True)])
