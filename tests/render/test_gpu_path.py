"""The GPU path without a GPU: the variant switch, device stats, what stays resident, the fallback
when the device's memory is full, and benchmarks/gpu.py in its CI-sized form (on PoCL with the gpu
variant: the kernels a GPU runs, work-groups of 64, local memory and atomics)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyopencl")

from viewer.errors import UgviewError  # noqa: E402
from viewer.model import Camera, TransferFunction  # noqa: E402
from viewer.preprocess.generate import demo_mesh, holed_mesh  # noqa: E402
from viewer.render import cl as clmod  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def test_variant_switch_and_its_errors(monkeypatch):
    monkeypatch.delenv("UGVIEW_CL_VARIANT", raising=False)
    default = clmod.get_runtime()
    assert default.variant == clmod.default_variant(default.device)
    gpu, cpu = clmod.get_runtime(variant="gpu"), clmod.get_runtime(variant="cpu")
    assert (gpu.variant, gpu.local_size, gpu.serial) == ("gpu", clmod.GPU_LOCAL, False)
    assert (cpu.variant, cpu.local_size, cpu.serial) == ("cpu", 1, True)
    monkeypatch.setenv("UGVIEW_CL_VARIANT", "GPU")
    assert clmod.get_runtime() is gpu
    monkeypatch.setenv("UGVIEW_CL_VARIANT", "vector")
    with pytest.raises(UgviewError, match="UGVIEW_CL_VARIANT"):
        clmod.get_runtime()


def test_devices_shows_the_variant(monkeypatch):
    env = {**os.environ, "UGVIEW_CL_VARIANT": "gpu"}
    r = subprocess.run([sys.executable, "-m", "viewer.cli", "devices"], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "gpu kernels (work-groups of 64)" in r.stdout
    env["UGVIEW_CL_VARIANT"] = "bogus"
    r = subprocess.run([sys.executable, "-m", "viewer.cli", "devices"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and r.stderr.strip().startswith("ugview: error: UGVIEW_CL_VARIANT")


@pytest.mark.parametrize("method", ["zsweep", "ooc", "mir"])
def test_stats_report_variant_launches_and_bytes(method, cl_variant, tmp_path):
    from viewer.io.ugm import write_ugm

    mesh = tmp_path / "m.ugm"
    write_ugm(mesh, demo_mesh(2000))
    stats = tmp_path / "s.json"
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "viewer.cli", "render", str(mesh), "--method", method, "--size", "48x40",
                        "-o", str(tmp_path / "o.png"), "--stats", str(stats), "--quiet"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    st = json.loads(stats.read_text())
    assert st["cl_variant"] == cl_variant
    assert st["cl_local_size"] == (64 if method == "mir" or cl_variant == "gpu" else 1)
    assert st["launches"] >= 1
    assert st["bytes_from_device"] >= 48 * 40 * 16  # at least the image came back
    assert st["bytes_to_device"] > 0


def test_mesh_and_table_stay_resident_across_frames_in_the_gpu_variant():
    from viewer.render.zsweep import render_zsweep

    rt = clmod.get_runtime(variant="gpu")
    m = demo_mesh(3000)
    tf = TransferFunction.default(m.scalar_range, m.bounds)
    cam = Camera.reset_to(m.bounds)
    first, second = {}, {}
    render_zsweep(m, cam, tf, 40, 40, runtime=rt, stats=first)
    render_zsweep(m, cam.azimuth(10), tf, 40, 40, runtime=rt, stats=second)
    cells_bytes = m.n_cells * 16
    assert first["bytes_to_device"] - second["bytes_to_device"] >= cells_bytes  # no cells the 2nd time
    assert second["launches"] == first["launches"]
    # in the cpu variant device buffers are process memory: a mesh over the digest size (1 MiB of
    # cells) is uploaded per render, not kept
    cpu = clmod.get_runtime(variant="cpu")
    big = demo_mesh(80_000)
    assert big.n_cells * 16 > clmod.RESIDENT_DIGEST_BYTES
    a, b = {}, {}
    render_zsweep(big, cam, tf, 40, 40, runtime=cpu, stats=a)
    render_zsweep(big, cam.azimuth(10), tf, 40, 40, runtime=cpu, stats=b)
    assert b["bytes_to_device"] >= big.n_cells * 16


def test_a_full_device_runs_fewer_tiles_at_once_then_says_what_to_do(monkeypatch):
    from viewer.render.zsweep import render_zsweep

    m = holed_mesh(6)
    cam = Camera.reset_to(m.bounds).azimuth(20)
    tf = TransferFunction.default(m.scalar_range, m.bounds)
    rt = clmod.get_runtime(variant="gpu")
    want = render_zsweep(m, cam, tf, 64, 64, tile=16, runtime=rt)
    real = clmod.Runtime.buffer
    per_slot = 16 * 16 * 128 * 16

    def small_device(self, nbytes, flags=None, host=None):
        if int(host.nbytes if host is not None else nbytes) > 2 * per_slot:
            raise clmod.DeviceMemoryError("test: the device is full")
        return real(self, nbytes, flags, host)

    monkeypatch.setattr(clmod.Runtime, "buffer", small_device)
    got = render_zsweep(m, cam, tf, 64, 64, tile=16, runtime=rt)
    assert np.array_equal(got, want)

    def full_device(self, nbytes, flags=None, host=None):
        raise clmod.DeviceMemoryError("test: the device is full")

    monkeypatch.setattr(clmod.Runtime, "buffer", full_device)
    with pytest.raises(UgviewError, match="--method ooc"):
        render_zsweep(m, cam, tf, 64, 64, tile=16, runtime=rt)


@pytest.mark.slow
def test_gpu_benchmark_runs_end_to_end_ci_sized(tmp_path):
    out = tmp_path / "results-gpu.md"
    env = {**os.environ, "UGVIEW_CL_VARIANT": "gpu"}
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    text = out.read_text()
    assert "All pass" in text and "kernel variant **gpu**" in text
    for method in ("| zsweep", "| ooc", "| mir ", "| mir re-composite"):
        assert method in text


def test_device_radix_sort_is_the_host_order_ties_included():
    from viewer.render.mir_build import canonical_ties
    from viewer.render.mir_cache import RECORD
    from viewer.render.mir_sort import DeviceRecords

    rt = clmod.get_runtime(variant="gpu")
    rng = np.random.default_rng(7)
    n = 40_000
    r = np.zeros(n, RECORD)
    pix = rng.integers(0, 3000, n).astype(np.uint64)
    z = rng.integers(0, 2**32, n).astype(np.uint64)
    pix[::5], z[::5] = 11, 4242  # a long run of equal keys, payloads in no order
    r["key"] = (pix << np.uint64(32)) | z
    r["zb"], r["sf"], r["sb"] = rng.random(n), rng.random(n), rng.random(n)
    dev = DeviceRecords(rt, n + 100)
    assert dev.append(r[:12345]) and dev.append(r[12345:])
    dev.sort(3000)
    want = np.concatenate(list(canonical_ties([r[np.argsort(r["key"], kind="stable")]])))
    assert np.array_equal(dev.read(0, n), want)
    assert not dev.append(r[:200])  # over its capacity: refused, nothing added


def _mir_entry(mesh, cam, tf, cache, variant):  # noqa: ANN001, ANN202
    """(image, the entry's records, where they were sorted) of an 80 x 64 MIR render on ``variant``."""
    from viewer.render.mir import render_mir
    from viewer.render.mir_cache import MirEntry

    st: dict = {}
    view = render_mir(mesh, cam, tf, 80, 64, cache_dir=cache, stats=st, progress=False,
                      runtime=clmod.get_runtime(variant=variant))
    with MirEntry(view.path) as e:
        out = (view.image.copy(), e.read(0, e.n_records), st["mir_sort"])
    view.close()
    return out


@pytest.mark.parametrize("headroom", [1.3, 0.2], ids=["fits", "outgrows-the-estimate"])
def test_mir_sorted_on_the_device_writes_the_host_entry(headroom, tmp_path, monkeypatch):
    from viewer.render import mir_sort

    monkeypatch.setattr(mir_sort, "HEADROOM", headroom)
    monkeypatch.setenv("UGVIEW_MIR_BANDS", "0")  # the sort paths; the banded build is tested below
    m = demo_mesh(4000)
    cam = Camera.reset_to(m.bounds).azimuth(30).elevation(20)
    tf = TransferFunction.default(m.scalar_range, m.bounds)
    out = {variant: _mir_entry(m, cam, tf, tmp_path / variant, variant) for variant in ("cpu", "gpu")}
    assert out["cpu"][2] == "host"
    assert out["gpu"][2] == ("device" if headroom > 1 else "host")
    assert np.array_equal(out["cpu"][1], out["gpu"][1])  # the same entry, bit for bit
    assert np.array_equal(out["cpu"][0], out["gpu"][0])


def test_mir_banded_build_writes_the_host_entry_on_both_variants(tmp_path, monkeypatch):
    m = demo_mesh(4000)
    cam = Camera.reset_to(m.bounds).azimuth(30).elevation(20)
    tf = TransferFunction.default(m.scalar_range, m.bounds)
    out = {}
    for name, variant, bands in (("host", "cpu", "0"), ("cpu", "cpu", "1"), ("gpu", "gpu", "1")):
        monkeypatch.setenv("UGVIEW_MIR_BANDS", bands)
        out[name] = _mir_entry(m, cam, tf, tmp_path / name, variant)
    assert out["host"][2] == "host" and out["cpu"][2] == "band" and out["gpu"][2] == "band"
    for name in ("cpu", "gpu"):
        assert np.array_equal(out[name][1], out["host"][1])  # the same entry, bit for bit
        assert np.array_equal(out[name][0], out["host"][0])


def test_auto_goes_out_of_core_when_the_mesh_does_not_fit_the_gpu():
    from types import SimpleNamespace

    from viewer.render.dispatch import _device_fit, mesh_bytes

    need = mesh_bytes(1_000_000, 200_000)
    small_gpu = SimpleNamespace(is_cpu=False, global_mem=need)  # half of it is less than the mesh
    big_gpu = SimpleNamespace(is_cpu=False, global_mem=4 * need)
    cpu = SimpleNamespace(is_cpu=True, global_mem=need)  # the host budget decides there
    assert _device_fit("zsweep", small_gpu, 1_000_000, 200_000) == "ooc"
    assert _device_fit("zsweep", big_gpu, 1_000_000, 200_000) == "zsweep"
    assert _device_fit("zsweep", cpu, 1_000_000, 200_000) == "zsweep"
