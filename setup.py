"""Builds prhea's optional native kernel; everything else is in pyproject.toml.

The kernel (batched rollouts and the learning step) is plain C loaded with ctypes (no Python
C API, no MuJoCo headers). If it cannot be compiled, installation goes on and prhea falls
back to Python threads calling mj_step, and to JAX for learning.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "prhea._native",
            sources=["src/prhea/_native.c", "src/prhea/_learn.c"],
            depends=["src/prhea/_native.h"],
            extra_compile_args=["-O3", "-std=gnu11", "-fno-math-errno", "-fno-trapping-math"],
            extra_link_args=["-pthread", "-lm"],
            optional=True,
        )
    ]
)
