"""The optional native estimator kernel (hapjax/estimator/csrc/fk.cc, docs/performance.md).

Everything else is in pyproject.toml. The kernel is built when the package is installed; a
build that fails (no C++ compiler, no OpenMP) is reported and skipped, and hapjax then runs
its pure-JAX kernel. ``HAPJAX_NATIVE_CFLAGS`` replaces the optimisation flags (default
``-O3 -march=native -fno-math-errno``; ``-march=native`` builds for the installing machine);
``HAPJAX_NATIVE=0`` skips the build.
"""

import os
import shlex

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCE = "hapjax/estimator/csrc/fk.cc"
DEFAULT_FLAGS = "-O3 -march=native -fno-math-errno"


class OptionalBuildExt(build_ext):
    """build_ext that reports a failed build of the kernel instead of failing the install."""

    def run(self):
        try:
            super().run()
        except Exception as err:  # noqa: BLE001 - any compiler or platform failure
            self._skipped(err)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as err:  # noqa: BLE001
            self._skipped(err)

    @staticmethod
    def _skipped(err):
        print(f"hapjax: the native kernel was not built ({err}); the pure-JAX kernel will run")


def extensions():
    if os.environ.get("HAPJAX_NATIVE", "1") == "0":
        return []
    flags = shlex.split(os.environ.get("HAPJAX_NATIVE_CFLAGS", DEFAULT_FLAGS))
    record = " ".join(["-std=c++17", *flags, "-fopenmp"]).replace('"', "")
    return [Extension(
        "hapjax.estimator._fk_native",
        sources=[SOURCE],
        include_dirs=["hapjax/estimator/csrc/include"],
        extra_compile_args=["-std=c++17", *flags, "-fopenmp", f'-DHAPJAX_NATIVE_FLAGS="{record}"'],
        extra_link_args=["-fopenmp"],
        language="c++",
        optional=True,
    )]


setup(ext_modules=extensions(), cmdclass={"build_ext": OptionalBuildExt})
