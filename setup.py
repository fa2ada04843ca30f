"""Build of the optional compiled kernel (everything else is in pyproject.toml).

``stiffbayes.kinematics._kinematics_cpu`` is an XLA FFI handler for the batched base-frame
Jacobian on CPU. It needs the XLA FFI headers that jaxlib ships (a build requirement)
and a C++17 compiler; if either is missing the package installs without it and
``jacobian_base`` runs its pure-JAX core instead (same results).
"""

import os

from setuptools import Extension, setup


def _ffi_include_dir():
    try:
        import jaxlib
    except ImportError:
        return None
    path = os.path.join(os.path.dirname(os.path.abspath(jaxlib.__file__)), "include")
    return path if os.path.isfile(os.path.join(path, "xla", "ffi", "api", "ffi.h")) else None


_include = _ffi_include_dir()
_ext = []
if _include is not None and os.environ.get("STIFFBAYES_BUILD_NATIVE", "1") != "0":
    _ext.append(Extension(
        "stiffbayes.kinematics._kinematics_cpu",
        sources=["src/stiffbayes/kinematics/_kinematics_cpu.cc"],
        language="c++",
        # -isystem: the jaxlib headers' own warnings are not ours; -ffp-contract=off: no
        # FMA contraction, so results do not depend on the instruction set picked at run time
        extra_compile_args=["-std=c++17", "-O3", "-g0", "-ffp-contract=off", "-fno-math-errno", "-isystem", _include],
        optional=True,
    ))

setup(ext_modules=_ext)
