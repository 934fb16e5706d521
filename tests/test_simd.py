"""The SIMD pin (sim/__init__.py): numpy and torch run their x86-64-v3 code on every x86-64
machine, so one with AVX-512 computes the same bits as one without it."""
import json
import os
import platform
import subprocess
import sys

import pytest

PROBE = """
import json, sys
import sim, numpy, torch
from numpy._core._multiarray_umath import __cpu_features__ as f
print(json.dumps({"level": sim.SIMD_LEVEL, "v4": bool(f.get("X86_V4")),
                  "torch": torch.backends.cpu.get_cpu_capability()}))
"""


def _probe(**env) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if k not in ("FUMP_SIMD", "NPY_DISABLE_CPU_FEATURES", "ATEN_CPU_CAPABILITY")}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         check=True, env=clean | env)
    return json.loads(out.stdout)


def _has_avx512() -> bool:
    try:
        return "avx512f" in open("/proc/cpuinfo").read()
    except OSError:
        return False


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="the pin is for x86-64")
def test_importing_sim_pins_numpy_and_torch_to_avx2():
    pinned = _probe()
    assert pinned["level"] == "x86-64-v3" and not pinned["v4"]
    assert pinned["torch"] in ("AVX2", "DEFAULT")  # DEFAULT: a machine without AVX2
    native = _probe(FUMP_SIMD="native")
    assert native["level"] == "native"
    if _has_avx512():  # only here do the two differ
        assert native["v4"] and native["torch"] == "AVX512"


def test_the_provenance_of_a_run_names_its_simd_level():
    from experiments.kit.config import provenance

    simd = provenance()["simd"]
    assert simd["level"] in ("x86-64-v3", "native") and simd["machine"]
