"""The compiled twins (farm/compiled.py): Cython source built into extension modules by the
package's own build, so that ``pip install -e .`` (make demo, make test, CI) compiles them from
nothing with gcc and Python's headers. Everything else is in pyproject.toml."""

from Cython.Build import cythonize
from setuptools import Extension, setup

# no contraction of a * b + c into one fused rounding: the twins must round as NumPy does
FLAGS = ["-O2", "-ffp-contract=off"]

# optional: where no compiler works the install still succeeds, and the pure originals run (a
# worker says which in its platform; tests/test_compiled.py fails on a build that compiled nothing)

TWINS = [
    Extension("farm._forces", ["farm/_forces.pyx"], extra_compile_args=FLAGS, optional=True),
    Extension("farm._genes", ["farm/_genes.pyx"], extra_compile_args=FLAGS, optional=True),
    Extension("farm._wire", ["farm/_wire.pyx"], extra_compile_args=FLAGS, optional=True),
    Extension("record._packing", ["record/_packing.pyx"], extra_compile_args=FLAGS, optional=True),
]

setup(ext_modules=cythonize(TWINS, language_level=3))
