"""Cold start (issue 17): the warm-up reaches every cached kernel, and a fresh process then compiles nothing."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from o3d_fluidsurf.cli import warmup

ROOT = Path(__file__).resolve().parents[1]


def test_warmup_lists_every_cached_kernel():
    """Each ``njit(cache=True…)`` in the kernel modules is one entry of cached_kernels (none slips past the check)."""
    found = warmup.cached_kernels()
    declared = 0
    for name in warmup.kernel_modules():
        src = (ROOT / (name.replace(".", "/") + ".py")).read_text()
        declared += len(re.findall(r"cache=True", src))
    assert len(found) == declared
    assert all(type(d._cache).__name__ != "NullCache" for d in found.values())


_PROBE = """
import json, sys
import numpy as np
import o3d_fluidsurf as fs
from o3d_fluidsurf.cli import warmup
pts = warmup.scene(1)
for threads in (1, 2):
    s = fs.reconstruct(pts, 1.0, threads=threads)
s.to_mesh()
print(json.dumps(warmup.compile_report()))
"""


@pytest.mark.slow
def test_fresh_process_loads_the_cache_without_compiling(tmp_path):
    """After the warm-up (into an empty cache dir), a new process's reconstruct and mesh compile nothing.

    Slow: the warm-up compiles every kernel (1–5 min on 2 shared cores).
    """
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    env.pop("O3D_FLUIDSURF_KERNELS", None)
    subprocess.run([sys.executable, "-m", "o3d_fluidsurf", "warmup", "--quiet"], env=env, check=True, cwd=ROOT)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, check=True, cwd=ROOT, capture_output=True, text=True
    ).stdout
    report = json.loads(out.strip().splitlines()[-1])
    assert sum(v["hits"] for v in report.values()) > 10
    assert {k: v for k, v in report.items() if v["misses"]} == {}
    # and the warm-up's own check agrees
    subprocess.run(
        [sys.executable, "-m", "o3d_fluidsurf", "warmup", "--quiet", "--check"], env=env, check=True, cwd=ROOT
    )
