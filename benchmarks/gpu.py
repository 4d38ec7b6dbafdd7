"""GPU benchmark and correctness subset: writes benchmarks/results-gpu.md.

One script for the moment a GPU is at hand (issue: the GPU path). On a machine with a GPU OpenCL
driver it runs, in under 8 minutes:

1. ``ugview devices`` (which device and kernel variant each would use);
2. the correctness subset on the GPU: every method (in-core ZSweep, out-of-core ZSweep, MIR)
   against the float64 oracle on three small meshes (the non-convex demo mesh with its hole,
   slivers, a grid seen exactly along its shared faces and edges), and the GPU's image against
   PoCL's (cpu variant) within 1/255;
3. Blunt Fin at 512, 1024 and 2048 (zsweep, ooc, mir and a transfer-function re-composite);
4. Blunt Fin x8 and x64 (1:8 subdivisions) at 1024 (ooc and, where it fits, zsweep),

with seconds (medians of warm renders in one process, the way the window renders: the mesh and
the transfer-function table stay resident on the device, each frame a new camera), frames per
second, cells per second, MIR segments per second, launches, bytes moved and device bytes
allocated. ``--quick`` is the CI-sized form (the generated demo mesh at small sizes; on PoCL with
``UGVIEW_CL_VARIANT=gpu`` it exercises the same code paths in well under a minute).

``python benchmarks/gpu.py [--quick] [--out FILE] [--budget SECONDS] [--device SPEC]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from common import DATA, ROOT, machine, markdown_table  # noqa: E402

TOL = 1 / 255
OUT = ROOT / "benchmarks" / "results-gpu.md"
TARGETS = ("Targets on one H100 or H200 (issue 10): Blunt Fin 1024 x 1024 in-core ZSweep at 30 fps or more; "
           "Blunt Fin x64 (12 M cells) 1024 x 1024 in core in 0.5 s or less; MIR Blunt Fin 1024 x 1024 in "
           "0.3 s or less; a transfer-function re-composite at 1024 x 1024 in 20 ms or less.")


def _oracle():
    from oracle import render_reference  # tests/oracle.py (tests/ is on sys.path above)

    return render_reference


def correctness(gpu, pocl, work: Path) -> tuple[list[list], bool]:
    """Every method on three small meshes: against the oracle and against PoCL's cpu variant."""
    from kernel_check import scenes

    from viewer.preprocess.metacells import build_metacells
    from viewer.render.mir import render_mir
    from viewer.render.ooc import render_ooc
    from viewer.render.zsweep import render_zsweep

    render_reference = _oracle()
    rows, ok = [], True
    for name, mesh, cam, tf, size in scenes():
        ref = render_reference(mesh, cam, tf, size, size)
        ugc = work / f"{name}.ugc"
        build_metacells(mesh, ugc, vertices_per_metacell=48, progress=False)
        for method in ("zsweep", "ooc", "mir"):
            imgs = []
            for rt in (gpu, pocl):
                if method == "zsweep":
                    imgs.append(render_zsweep(mesh, cam, tf, size, size, tile=8, runtime=rt))
                elif method == "ooc":
                    imgs.append(render_ooc(ugc, cam, tf, size, size, tile=8, runtime=rt))
                else:
                    v = render_mir(mesh, cam, tf, size, size, cache_dir=work / f"cache-{rt.variant}-{id(rt)}",
                                   runtime=rt, progress=False)
                    imgs.append(v.image)
                    v.close()
            e_ref, e_pocl = float(np.abs(imgs[0] - ref).max()), float(np.abs(imgs[0] - imgs[1]).max())
            good = e_ref <= TOL and e_pocl <= TOL
            ok &= good
            rows.append([name, method, f"{size}x{size}", f"{255 * e_ref:.3f}", f"{255 * e_pocl:.3f}",
                         "pass" if good else "FAIL"])
    return rows, ok


def _median_time(fn, repeats: int) -> tuple[float, dict]:
    times, last = [], {}
    for i in range(repeats):
        st: dict = {}
        t = time.perf_counter()
        fn(i, st)
        times.append(time.perf_counter() - t)
        last = st
    return statistics.median(times), last


class Bench:
    def __init__(self, rt, work: Path, repeats: int, budget: float) -> None:
        self.rt, self.work, self.repeats = rt, work, repeats
        self.t_end = time.perf_counter() + budget
        self.rows: list[list] = []
        self.skipped: list[str] = []

    def left(self) -> float:
        return self.t_end - time.perf_counter()

    def row(self, label: str, method: str, size: int, cells: int, seconds: float, st: dict) -> None:
        seg = st.get("segments")
        self.rows.append([label, method, f"{size}x{size}", f"{seconds:.4f}", f"{1 / seconds:.1f}",
                          f"{cells / seconds / 1e6:.1f}",
                          f"{seg / seconds / 1e6:.1f}" if seg else "n/a",
                          int(st.get("launches", 0)), f"{st.get('bytes_to_device', 0) / 1e6:.1f}",
                          f"{st.get('bytes_from_device', 0) / 1e6:.1f}",
                          f"{st.get('device_bytes_allocated', 0) / 1e6:.0f}"])
        print(f"  {label} {method} {size}: {seconds:.4f} s", flush=True)

    def mesh_set(self, label: str, mesh, ugc: Path | None, sizes: list[int], methods: list[str]) -> None:
        from viewer.model import Camera, TransferFunction
        from viewer.render.dispatch import mesh_bytes
        from viewer.render.mir import MirView, render_mir
        from viewer.render.ooc import render_ooc
        from viewer.render.zsweep import render_zsweep

        base = Camera.reset_to(mesh.bounds).azimuth(30).elevation(20)
        tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
        rt = self.rt
        for size in sizes:
            for method in methods:
                if self.left() < 0:
                    self.skipped.append(f"{label} {method} {size} (time budget)")
                    continue
                if method == "zsweep" and mesh_bytes(mesh.n_cells, mesh.n_points) > rt.global_mem // 2:
                    self.skipped.append(f"{label} zsweep {size} (does not fit the device's memory)")
                    continue

                def cam(i: int):
                    return base.azimuth(0.5 * i)  # a new camera each frame, as in the window

                if method == "zsweep":
                    render_zsweep(mesh, cam(0), tf, size, size, runtime=rt)  # warm: build, resident mesh
                    s, st = _median_time(lambda i, st, size=size: render_zsweep(mesh, cam(i + 1), tf, size, size,
                                                                     runtime=rt, stats=st, memory=1 << 30),
                                         self.repeats)
                    self.row(label, "zsweep", size, mesh.n_cells, s, st)
                elif method == "ooc":
                    render_ooc(ugc, cam(0), tf, size, size, runtime=rt)
                    s, st = _median_time(lambda i, st, size=size: render_ooc(ugc, cam(i + 1), tf, size, size, runtime=rt,
                                                                  stats=st, memory=256 << 20), self.repeats)
                    self.row(label, "ooc", size, mesh.n_cells, s, st)
                else:
                    entries: list = []

                    def full(i: int, st: dict, size: int = size, entries: list = entries) -> None:
                        v = render_mir(mesh, cam(i + 1), tf, size, size, runtime=rt, stats=st, progress=False,
                                       cache_dir=self.work / f"mir-{label}-{size}-{i}", memory=1 << 30)
                        entries.append(v.path)
                        v.close()

                    s, st = _median_time(full, max(1, self.repeats // 2))
                    self.row(label, "mir", size, mesh.n_cells, s, st)
                    with MirView(entries[-1], runtime=rt, memory=1 << 30) as view:
                        view.composite(tf)  # the records go resident on the second call
                        tfs = [TransferFunction.default(mesh.scalar_range, mesh.bounds) for _ in range(4)]
                        for k, t in enumerate(tfs):
                            t.unit_distance *= 1.0 + 0.1 * k

                        def recomp(i: int, st: dict, view: MirView = view, tfs: list = tfs) -> None:
                            view.composite(tfs[i % len(tfs)], stats=st)

                        s, st = _median_time(recomp, self.repeats)
                        self.row(label, "mir re-composite", size, mesh.n_cells, s, st)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI-sized: the demo mesh at small sizes")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--budget", type=float, default=360.0, help="seconds for the performance part")
    ap.add_argument("--device", default=None, help="UGVIEW_CL_DEVICE spec (default: the first GPU)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()

    from viewer.io import load
    from viewer.preprocess.generate import demo_mesh
    from viewer.preprocess.metacells import build_metacells
    from viewer.preprocess.subdivide import subdivide
    from viewer.render.cl import describe_device, get_runtime, list_devices

    devices = subprocess.run([sys.executable, "-m", "viewer.cli", "devices"], capture_output=True, text=True,
                             env={**os.environ, **({"UGVIEW_CL_DEVICE": args.device} if args.device else {})})
    gpu = get_runtime(args.device)
    pocl_spec = next((k for k, d in list_devices() if "portable" in d.platform.name.lower()), None)
    pocl = get_runtime(pocl_spec, "cpu") if pocl_spec else None
    print(f"device: {gpu.name}, {gpu.variant} kernels; reference: {pocl.name if pocl else 'none'}", flush=True)

    lines = ["# GPU results\n", f"Written by `python benchmarks/gpu.py{' --quick' if args.quick else ''}` "
             f"on {time.strftime('%Y-%m-%d %H:%M')}: {describe_device(gpu.device)}, kernel variant "
             f"**{gpu.variant}** (work-groups of {gpu.local_size}); host {machine()}.\n",
             "## Devices\n", "```", (devices.stdout + devices.stderr).strip(), "```\n"]
    with tempfile.TemporaryDirectory(prefix="ugview-gpu-") as tmp:
        work = Path(tmp)
        print("correctness subset ...", flush=True)
        if pocl is not None:
            rows, ok = correctness(gpu, pocl, work)
            lines += ["## Correctness subset\n",
                      f"Every method on the GPU device against the float64 oracle and against PoCL's cpu "
                      f"variant (max error in 1/255 units per channel; pass: both <= 1). "
                      f"**{'All pass' if ok else 'FAILURES'}.**\n",
                      markdown_table(["mesh", "method", "size", "vs oracle", "vs PoCL", "result"], rows), ""]
        else:
            ok = True
            lines += ["## Correctness subset\n", "PoCL not found: no reference device.\n"]

        bench = Bench(gpu, work, repeats=3 if args.quick else 7, budget=args.budget)
        print("performance ...", flush=True)
        if args.quick:
            x1 = demo_mesh(20_000)
            x1_path = work / "x1.ugm"
            from viewer.io.ugm import write_ugm

            write_ugm(x1_path, x1)
            sizes, big_size, label = [64, 128], 128, "demo"
        else:
            xyz, q = DATA / "bluntfinxyz.bin", DATA / "bluntfinq.bin"
            x1 = load(xyz, q=q)
            x1_path = work / "x1.ugm"
            from viewer.io.ugm import write_ugm

            write_ugm(x1_path, x1)
            sizes, big_size, label = [512, 1024, 2048], 1024, "Blunt Fin"
        ugc1 = work / "x1.ugc"
        build_metacells(x1_path, ugc1, progress=False)
        bench.mesh_set(f"{label} x1", x1, ugc1, sizes, ["zsweep", "ooc", "mir"])
        for levels, tag in ((1, "x8"), (2, "x64")):
            if args.quick and levels == 2:
                break
            if bench.left() < 60:
                bench.skipped.append(f"{label} {tag} (time budget)")
                continue
            t = time.perf_counter()
            path = work / f"{tag}.ugm"
            subdivide(x1_path, levels, path, memory=1 << 30, progress=False)
            ugc = work / f"{tag}.ugc"
            build_metacells(path, ugc, memory=1 << 30, progress=False)
            mesh = load(path)
            print(f"  built {tag}: {mesh.n_cells:,} cells in {time.perf_counter() - t:.0f} s", flush=True)
            bench.mesh_set(f"{label} {tag}", mesh, ugc, [big_size], ["ooc", "zsweep"])
            del mesh

    lines += ["## Performance\n", TARGETS + "\n",
              "Seconds are medians of warm renders in one process, each frame a new camera (the mesh and the "
              "transfer-function table resident on the device); MIR full renders build a fresh cache entry "
              "each (project, sort, composite). Cells/s: mesh cells over seconds; segments/s: MIR records "
              "over seconds. Launches and MB moved are those of the last measured frame; 'alloc MB' sums the "
              "device buffers that frame created (an upper bound of its device memory).\n",
              markdown_table(["mesh", "method", "size", "seconds", "fps", "M cells/s", "M segments/s",
                              "launches", "MB to device", "MB from device", "alloc MB"], bench.rows), ""]
    if bench.skipped:
        lines += ["Not run: " + "; ".join(bench.skipped) + ".\n"]
    lines += [f"Total {time.perf_counter() - t0:.0f} s.\n"]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
