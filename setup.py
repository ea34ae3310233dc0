"""Build script: only the C extensions live here; metadata is in pyproject.toml."""

from setuptools import Extension, setup

ext_modules: list = [
    # The squeeze-film solver kernel (buffer protocol only: no numpy headers needed to build).
    Extension("sim._squeeze", ["sim/squeeze.c"], extra_compile_args=["-O3", "-Wall", "-Wextra"]),
    # The emulator's physics step, bit for bit the arithmetic of sim/plant.py: no fused
    # multiply-adds (Python rounds every product), whatever CFLAGS the build gets.
    Extension("sim._plant", ["sim/_plant.c"],
              extra_compile_args=["-O2", "-Wall", "-Wextra", "-ffp-contract=off"]),
]

setup(ext_modules=ext_modules)
