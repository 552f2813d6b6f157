"""Builds prhea's optional native kernel; everything else is in pyproject.toml.

The kernel (batched rollouts and the learning step) is plain C loaded with ctypes (no MuJoCo
headers). It is built as an extension module whose stub (`_native_module.c`) is the only use
of the Python C API, so that `import prhea._native` works too. If it cannot be compiled,
installation goes on and prhea falls back to Python threads calling mj_step, and to JAX for
learning. After editing the C sources of a checkout installed with `pip install -e .`, rerun
that command (`--no-deps` skips the dependencies): prhea refuses a library older than its
sources.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "prhea._native",
            sources=[
                "src/prhea/_native.c",
                "src/prhea/_learn.c",
                "src/prhea/_native_module.c",
            ],
            depends=["src/prhea/_native.h"],
            extra_compile_args=["-O3", "-std=gnu11", "-fno-math-errno", "-fno-trapping-math"],
            extra_link_args=["-pthread", "-lm"],
            optional=True,
        )
    ]
)
