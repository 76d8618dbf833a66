"""Builds the optional render kernel facesynth._kernels (C; AVX2 + FMA, and AVX-512 chosen at
run time); everything else is in pyproject.toml. Without a C compiler the install goes on and
facesynth uses OpenCV instead."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("facesynth._kernels", ["facesynth/_kernels.c"], extra_compile_args=["-O3", "-fno-math-errno", "-fno-trapping-math"], optional=True)])
