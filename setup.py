"""Build of the optional compiled kernel; everything else is declared in pyproject.toml.

host.calibration._kernel (host/calibration/_kernel.c) is the estimator's residual and Jacobian in
C. It is optional: when no C compiler is available the install still succeeds and the estimator
uses its numpy reference implementation (`irhs calibrate --kernel numpy` forces that one).
"""
from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "host.calibration._kernel", ["host/calibration/_kernel.c"], optional=True,
    extra_compile_args=["-O3", "-fno-math-errno", "-std=c99", "-Wall", "-Wextra", "-Wno-unused-parameter"])])
