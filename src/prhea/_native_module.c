/* The module stub of prhea's native library, so that `import prhea._native` succeeds.
 *
 * The library's functions (_native.c, _learn.c) are plain C, called through ctypes
 * (prhea/kernel.py); this file only lets setuptools build the library as an extension module
 * and lets Python import it. The module has no attributes of its own, and nothing else in the
 * library uses the Python C API.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT,
    "_native",
    "prhea's native kernel: plain C functions, loaded with ctypes by prhea.kernel.",
    0,
    NULL,
};

PyMODINIT_FUNC PyInit__native(void) { return PyModuleDef_Init(&native_module); }
