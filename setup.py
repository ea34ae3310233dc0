"""Build script: only the C extensions live here; metadata is in pyproject.toml."""

from setuptools import Extension, setup

ext_modules: list = [
    # The squeeze-film solver kernel (buffer protocol only: no numpy headers needed to build).
    Extension("sim._squeeze", ["sim/squeeze.c"], extra_compile_args=["-O2", "-Wall", "-Wextra"]),
]

setup(ext_modules=ext_modules)
