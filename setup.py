"""Build script: only the C extensions live here; metadata is in pyproject.toml."""

from setuptools import setup

ext_modules: list = []

setup(ext_modules=ext_modules)
