"""Build of the optional compiled kernel; everything else is declared in pyproject.toml.

host.calibration._kernel (host/calibration/_kernel.c) is the estimator's residual, Jacobian and
Levenberg-Marquardt solver in C. It is optional: when no C compiler is available the install still
succeeds and the estimator uses its numpy reference implementation (`irhs calibrate --kernel
numpy` forces that one). The module records the sha256 of the source it was built from; the
estimator does not use a build whose source has changed since (rebuild: pip install -e .).
"""
import hashlib
from pathlib import Path

from setuptools import Extension, setup

SOURCE = "host/calibration/_kernel.c"
SHA256 = hashlib.sha256((Path(__file__).parent / SOURCE).read_bytes()).hexdigest()

setup(ext_modules=[Extension(
    "host.calibration._kernel", [SOURCE], optional=True,
    define_macros=[("KERNEL_SOURCE_SHA256", f'"{SHA256}"')],
    extra_compile_args=["-O3", "-fno-math-errno", "-std=c99", "-Wall", "-Wextra",
                        "-Wno-unused-parameter"])])
