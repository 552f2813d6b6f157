"""Builds prhea's optional native rollout kernel; everything else is in pyproject.toml.

The kernel is plain C loaded with ctypes (no Python C API, no MuJoCo headers). If it cannot
be compiled, installation goes on and prhea falls back to Python threads calling mj_step.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "prhea._native",
            sources=["src/prhea/_native.c"],
            extra_compile_args=["-O2", "-std=c11"],
            extra_link_args=["-pthread"],
            optional=True,
        )
    ]
)
