"""The OpenCL runtime: one context, programs built once per context, kernels kept.

Device choice: ``UGVIEW_CL_DEVICE`` picks a device by ``platform:device``
index (``"0:1"``) or by a case-insensitive substring of its name
(``"pthread"``, ``"nvidia"``); otherwise the first GPU, else the first CPU
device (PoCL from ``pocl-binary-distribution``). Kernel sources live in the
``kernels/`` folder (package ``viewer.kernels``) and share headers by
``#include``; each ``(context, program, defines)`` is built once and its
kernel objects are cached (PyOpenCL warns when ``prg.name`` is fetched
repeatedly because every fetch makes a new kernel).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

from viewer.errors import UgviewError

INSTALL_HINT = "no OpenCL platform found: install the CPU driver with 'pip install pocl-binary-distribution'"


def kernels_dir() -> Path:
    return Path(str(resources.files("viewer.kernels")))


def _cl():  # imported lazily so `ugview info` etc. never need OpenCL
    import pyopencl as cl

    return cl


def list_devices() -> list[tuple[str, object]]:
    """``[("p:d", device), ...]`` for every device of every platform."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    out = []
    for pi, p in enumerate(platforms):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        out.extend((f"{pi}:{di}", d) for di, d in enumerate(devs))
    return out


def describe_device(dev: object) -> str:
    cl = _cl()
    kind = cl.device_type.to_string(dev.type)  # type: ignore[attr-defined]
    return f"{dev.name.strip()} [{kind}, {dev.platform.name.strip()}]"  # type: ignore[attr-defined]


def choose_device(spec: str | None = None) -> object:
    cl = _cl()
    devices = list_devices()
    if not devices:
        raise UgviewError(INSTALL_HINT)
    spec = spec if spec is not None else os.environ.get("UGVIEW_CL_DEVICE")
    if spec:
        for key, d in devices:
            if spec == key or spec.lower() in d.name.lower() or spec.lower() in d.platform.name.lower():  # type: ignore[attr-defined]
                return d
        raise UgviewError(f"UGVIEW_CL_DEVICE={spec!r} matches no OpenCL device; "
                          f"'ugview devices' lists them")
    gpus = [d for _, d in devices if d.type & cl.device_type.GPU]  # type: ignore[attr-defined]
    return gpus[0] if gpus else devices[0][1]


@dataclass
class Runtime:
    """A context and queue on one device, with its built programs and kernels."""

    device: object
    context: object
    queue: object
    _programs: dict = field(default_factory=dict)
    _kernels: dict = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def name(self) -> str:
        return describe_device(self.device)

    @property
    def is_cpu(self) -> bool:
        return bool(self.device.type & _cl().device_type.CPU)  # type: ignore[attr-defined]

    def program(self, name: str, defines: dict[str, object] | None = None) -> object:
        """Build ``kernels/<name>.cl`` once for these defines."""
        cl = _cl()
        key = (name, tuple(sorted((defines or {}).items())))
        with self._lock:
            prg = self._programs.get(key)
            if prg is None:
                src = (kernels_dir() / f"{name}.cl").read_text()
                opts = [f"-I{kernels_dir()}"] + [f"-D{k}={v}" for k, v in sorted((defines or {}).items())]
                try:
                    prg = cl.Program(self.context, src).build(options=opts)
                except cl.RuntimeError as e:
                    raise RuntimeError(f"OpenCL build of kernels/{name}.cl failed:\n{e}") from None
                self._programs[key] = prg
            return prg

    def kernel(self, program: str, kernel: str, defines: dict[str, object] | None = None) -> object:
        """The cached kernel object ``kernel`` of ``kernels/<program>.cl``.

        Kernel objects hold their arguments, so callers on different threads
        should use different queues or hold :attr:`launch_lock` while setting
        arguments and enqueuing.
        """
        key = (program, kernel, tuple(sorted((defines or {}).items())))
        k = self._kernels.get(key)
        if k is None:
            prg = self.program(program, defines)
            with self._lock:
                k = self._kernels.get(key)
                if k is None:
                    k = self._kernels[key] = getattr(prg, kernel)
        return k

    launch_lock: threading.RLock = field(default_factory=threading.RLock)


@cache
def _runtime_for(spec: str | None) -> Runtime:
    cl = _cl()
    dev = choose_device(spec)
    ctx = cl.Context([dev])
    return Runtime(device=dev, context=ctx, queue=cl.CommandQueue(ctx))


_runtime_lock = threading.Lock()


def get_runtime(spec: str | None = None) -> Runtime:
    """The process-wide runtime for the chosen device (see module docstring)."""
    with _runtime_lock:
        return _runtime_for(spec if spec is not None else os.environ.get("UGVIEW_CL_DEVICE"))


def prewarm(kernels: Callable[[Runtime], list[tuple[str, str, dict | None]]]) -> threading.Thread:
    """Create the runtime and build ``kernels(runtime)`` (``(program, kernel, defines)`` triples) on a
    background thread, so the OpenCL start-up (~0.1 s) overlaps reading the input. Errors are left
    for the renderer's own first call to raise."""
    def work() -> None:
        try:
            rt = get_runtime()
            for program, kernel, defines in kernels(rt):
                rt.kernel(program, kernel, defines)
        except Exception:  # noqa: BLE001 - the render reports it
            pass

    # not a daemon: the interpreter joins it before shutting down, so a command that fails fast
    # (a user error found while OpenCL still starts) exits cleanly instead of aborting in the driver
    t = threading.Thread(target=work, name="ugview-cl-prewarm", daemon=False)
    t.start()
    return t
