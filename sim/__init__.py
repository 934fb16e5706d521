"""MuJoCo scenes of wheeled vehicles on procedural road maps (no learning code here).

Importing ``sim`` (which every layer of the project does first, and which imports nothing
heavy) pins the SIMD code paths of numpy and torch to x86-64-v3 (AVX2 + FMA) on an x86-64
machine, before either loads. Their AVX-512 paths compute some functions (numpy's exp, sin,
sort; torch's matrix kernels) to other last bits, and the closed loop does not damp a
difference of that size: without the pin a machine with AVX-512 drives other episodes and
trains other models than one without it. ``FUMP_SIMD=native`` in the environment lifts the
pin (faster by about a tenth where AVX-512 exists; results then belong to that machine
kind). Both variables can also be set by hand; set ones are left alone.
"""
import os as _os
import platform as _platform
import sys as _sys

SIMD_LEVEL = "native" if _os.environ.get("FUMP_SIMD") == "native" else "x86-64-v3"
"""The SIMD level numpy and torch run at in this process (see the module docstring)."""


def _numpy_avx512_features() -> str:
    """numpy's names of its dispatched AVX-512 targets (numpy 2.4 grouped them)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(x) for x in version("numpy").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return "X86_V4 AVX512_ICL AVX512_SPR"
    if (major, minor) >= (2, 4):
        return "X86_V4 AVX512_ICL AVX512_SPR"
    return "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL " \
           "AVX512_ICL AVX512_SPR"


if SIMD_LEVEL != "native" and _platform.machine().lower() in ("x86_64", "amd64"):
    _features = getattr(_sys.modules.get("numpy._core._multiarray_umath"),
                        "__cpu_features__", {})
    if (_features.get("X86_V4") or _features.get("AVX512F")) \
            and "NPY_DISABLE_CPU_FEATURES" not in _os.environ:
        import warnings as _warnings

        _warnings.warn("numpy was imported before sim: its SIMD pin (sim/__init__.py) "
                       "cannot apply in this process, and numbers may differ in the last "
                       "bits from other machines; import sim first", stacklevel=2)
    _os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", _numpy_avx512_features())
    _os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")
