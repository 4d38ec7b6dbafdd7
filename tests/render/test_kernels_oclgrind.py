"""Every kernel under Oclgrind, in both variants: no data race, no invalid access, no barrier
divergence, and the image of PoCL within 1/255.

Oclgrind (Debian's ``oclgrind``) simulates an OpenCL device and checks every memory access of
every work item; ``OCLGRIND_DATA_RACES=1`` adds race detection on local and global memory. The
child process (tests/kernel_check.py) renders small scenes with every method, once on Oclgrind
(the ICD loader is pointed at it through ``OCL_ICD_VENDORS``) and once on PoCL. Any report
Oclgrind prints fails the test. ``.ci/run`` installs Oclgrind; without it these tests skip.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyopencl")

HERE = Path(__file__).resolve().parents[1]  # tests/, where kernel_check.py is
ICD_LIB = Path("/usr/lib/oclgrind/liboclgrind-rt-icd.so")
TOL = 1 / 255
VARIANTS = ("cpu", "gpu")


def _run(env: dict[str, str], out: Path) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith(("OCL_ICD", "OCLGRIND", "UGVIEW_CL"))}
    full.update(env)
    return subprocess.run([sys.executable, str(HERE / "kernel_check.py"), str(out)], env=full,
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def oclgrind_icd(tmp_path_factory) -> Path:
    if not ICD_LIB.exists():
        pytest.skip("Oclgrind is not installed (apt-get install oclgrind)")
    d = tmp_path_factory.mktemp("icd")
    (d / "oclgrind.icd").write_text(f"{ICD_LIB}\n")
    return d


@pytest.fixture(scope="module")
def pocl_images(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pocl")
    r = _run({"UGVIEW_CL_VARIANT": "cpu"}, out)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS)
def test_kernels_clean_under_oclgrind(variant, oclgrind_icd, pocl_images, tmp_path):
    env = {"OCL_ICD_VENDORS": str(oclgrind_icd), "OCLGRIND_DATA_RACES": "1",
           "UGVIEW_CL_VARIANT": variant, "UGVIEW_CL_DEVICE": "oclgrind"}
    r = _run(env, tmp_path)
    assert r.returncode == 0, f"kernel check failed on Oclgrind ({variant}):\n{r.stderr[-4000:]}"
    assert "kernel check: done" in r.stdout
    # Oclgrind reports on stderr (data races, invalid reads/writes, barrier divergence, API errors)
    assert r.stderr.strip() == "", f"Oclgrind reported ({variant}):\n{r.stderr[:6000]}"
    images = sorted(p.name for p in pocl_images.glob("*.npy"))
    assert len(images) >= 12
    for name in images:
        a, b = np.load(tmp_path / name), np.load(pocl_images / name)
        assert a.shape == b.shape
        if name.startswith("sort-"):  # sorted records, as float32 words: bit for bit
            assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), name
            continue
        assert np.isfinite(a).all(), name
        assert np.abs(a - b).max() <= TOL, f"{name}: Oclgrind {variant} differs from PoCL"
        assert b[..., 3].max() > 0.05, f"{name}: the scene must show something"
