"""Render the kernel-check scenes with every method and save the images (a child process).

``python tests/kernel_check.py OUT_DIR`` renders each scene of :data:`SCENES` with
in-core ZSweep, out-of-core ZSweep and MIR (projection, sort, composite from the
cache entry and from resident records) on whatever OpenCL device and kernel
variant the environment chooses (``UGVIEW_CL_DEVICE``, ``UGVIEW_CL_VARIANT``) and
writes ``OUT_DIR/<scene>-<method>.npy``. tests/render/test_kernels_oclgrind.py runs it
under Oclgrind (a simulated device that reports data races, out-of-bounds
accesses and barrier divergence) and compares the images with PoCL's; the scenes
are small because Oclgrind interprets every work item.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def scenes() -> list[tuple[str, object, object, object, int]]:
    """(name, mesh, camera, transfer function, size): the demo mesh with its hole, slivers, rays
    exactly through shared edges and faces; perspective and parallel."""
    from viewer.model import Camera, TetMesh, TransferFunction
    from viewer.preprocess import generate

    out = []
    demo = generate.demo_mesh(480)
    cam = Camera.reset_to(demo.bounds).azimuth(20).elevation(25)
    out.append(("demo", demo, cam, TransferFunction.default(demo.scalar_range, demo.bounds), 24))
    sl = generate.slivers()
    cam = Camera.reset_to(sl.bounds).azimuth(25).elevation(20)
    cam.parallel_projection = True
    tf = TransferFunction.default(sl.scalar_range, sl.bounds)
    tf.unit_distance = 0.01
    out.append(("slivers", sl, cam, tf, 16))
    u = np.arange(4, dtype=np.float64) * 0.5 - 0.5
    points, cells = generate.hex_grid_tets(np.stack(np.meshgrid(u, u, u, indexing="ij"), -1))
    grid = TetMesh(points, cells, (points[:, 0] + 0.5 * points[:, 1] + 1.0).astype(np.float32), "s")
    cam = Camera(position=[0.25, 0.25, 20.0], focal_point=[0.25, 0.25, 1.5], view_up=[0, 1, 0],
                 parallel_projection=True, parallel_scale=1.2)
    out.append(("edges", grid, cam, TransferFunction.default(grid.scalar_range, grid.bounds), 12))
    return out


def main(out_dir: str) -> int:
    from viewer.preprocess.metacells import build_metacells
    from viewer.render.mir import MirView, render_mir
    from viewer.render.ooc import render_ooc
    from viewer.render.zsweep import render_zsweep

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    warnings.simplefilter("ignore")
    for name, mesh, cam, tf, size in scenes():
        np.save(out / f"{name}-zsweep.npy", render_zsweep(mesh, cam, tf, size, size, tile=8))
        ugc = out / f"{name}.ugc"
        build_metacells(mesh, ugc, vertices_per_metacell=48, progress=False)
        np.save(out / f"{name}-ooc.npy", render_ooc(ugc, cam, tf, size, size, tile=8))
        import viewer.render.sweep as sweep  # two strips interleaved every 2 rows (the cpu variant's;
        cu, group = sweep.compute_units, sweep.GROUP  # the gpu variant's stay contiguous)
        sweep.compute_units, sweep.GROUP = (lambda rt: 2), 2
        np.save(out / f"{name}-ooc-strips.npy", render_ooc(ugc, cam, tf, size, size, tile=8))
        sweep.compute_units, sweep.GROUP = cu, group
        view = render_mir(mesh, cam, tf, size, size, cache_dir=out / "cache", progress=False)
        np.save(out / f"{name}-mir.npy", view.image)
        entry = view.path
        view.close()
        with MirView(entry, memory=1 << 20, resident_bytes=0) as v:  # banded, from the entry
            np.save(out / f"{name}-mir-banded.npy", v.composite(tf))
        with MirView(entry, memory=1 << 20, resident_bytes=1 << 30) as v:  # resident from the 2nd call
            v.composite(tf)
            np.save(out / f"{name}-mir-resident.npy", v.composite(tf))
            # an edit after a whole resident composite: the pixels it changes (mir_composite_list)
            np.save(out / f"{name}-mir-edit.npy", v.composite(tf.with_colormap("Viridis")))
    # another field re-composited from the segments (mir_append_interp, mir_composite_fields,
    # streamed on the first call and resident on the second)
    from viewer.model import TetMesh

    name, mesh, cam, tf, size = scenes()[0]
    b = (np.sin(3 * mesh.points[:, 1]) * (mesh.scalar_range[1] - mesh.scalar_range[0])).astype(np.float32)
    two = TetMesh(mesh.points, mesh.cells, mesh.scalar, mesh.scalar_name,
                  fields={mesh.scalar_name: mesh.scalar, "b": b + mesh.scalar_range[0]})
    with render_mir(two, cam, tf, size, size, cache_dir=out / "cache", progress=False, fields="auto") as v:
        np.save(out / f"{name}-mir-field-streamed.npy", v.composite(tf, field="b").copy())
        np.save(out / f"{name}-mir-field-resident.npy", v.composite(tf, field="b").copy())
    # the device radix sort (kernels/mir_sort.cl), which MIR uses in the gpu variant, run in this
    # variant too: records with runs of equal keys over more than one work-group's block
    from viewer.render.cl import get_runtime
    from viewer.render.mir_cache import RECORD
    from viewer.render.mir_sort import DeviceRecords

    rng = np.random.default_rng(3)
    n = 2500
    recs = np.zeros(n, RECORD)
    pix, z = rng.integers(0, 300, n).astype(np.uint64), rng.integers(0, 1 << 32, n).astype(np.uint64)
    pix[::4], z[::4] = 7, 99
    recs["key"] = (pix << np.uint64(32)) | z
    recs["zb"], recs["sf"], recs["sb"] = rng.random(n), rng.random(n), rng.random(n)
    dev = DeviceRecords(get_runtime(), n)
    dev.append(recs)
    import viewer.render.mir_sort as ms

    ms.BLOCK = 1024  # several work-groups
    dev.sort(300)
    np.save(out / "sort-records.npy", dev.read(0, n).view(np.float32).reshape(n, -1))
    print("kernel check: done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
