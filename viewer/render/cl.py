"""The OpenCL runtime: one context, programs built once per context, kernels kept.

Device choice: ``UGVIEW_CL_DEVICE`` picks a device by ``platform:device``
index (``"0:1"``) or by a case-insensitive substring of its name
(``"pthread"``, ``"nvidia"``); otherwise the first GPU, else the first CPU
device (PoCL from ``pocl-binary-distribution``).

Kernel variant: ``UGVIEW_CL_VARIANT=cpu|gpu`` builds and runs that variant of
every kernel on any device (PoCL included, which is how the GPU variant is
tested without a GPU); by default a CPU device gets ``cpu`` and any other
device ``gpu``. The ``cpu`` variant runs work-groups of one work item (a core
sweeps its tile as a plain loop, no atomics; MIR records are sorted by the
host's external sort); the ``gpu`` variant runs work-groups of
:data:`GPU_LOCAL` items sharing local memory through barriers and atomics,
keeps what it can resident on the device and sorts MIR records there.

Every transfer and launch goes through :meth:`Runtime.write`,
:meth:`Runtime.read` and :meth:`Runtime.launch`, which count them
(:class:`DeviceCounters`), so ``--stats`` reports ``launches``,
``bytes_to_device`` and ``bytes_from_device``. Kernel sources live in the
``kernels/`` folder (package ``viewer.kernels``) and share headers by
``#include``; each ``(context, program, defines)`` is built once and its
kernel objects are cached (PyOpenCL warns when ``prg.name`` is fetched
repeatedly because every fetch makes a new kernel).
"""

from __future__ import annotations

import hashlib
import os
import threading
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from viewer.errors import UgviewError, deferred_signals, quiet_compiler_noise

if TYPE_CHECKING:  # pyopencl's types; the module itself is imported lazily (_cl)
    import pyopencl as cl_t

INSTALL_HINT = "no OpenCL platform found: install the CPU driver with 'pip install pocl-binary-distribution'"
VARIANTS = ("cpu", "gpu")
RESIDENT_DIGEST_BYTES = 1 << 20  # Runtime.resident: arrays keyed by their bytes up to this size
RESIDENT_ENTRIES = 8
GPU_LOCAL = 64  # work-group size of the gpu variant (fixed: drivers build a kernel per local size)


def kernels_dir() -> Path:
    return Path(str(resources.files("viewer.kernels")))


def opencl() -> Any:
    """The pyopencl module, imported on first use (so `ugview info` etc. never need OpenCL)."""
    import pyopencl as cl

    return cl


def list_devices() -> list[tuple[str, cl_t.Device]]:
    """``[("p:d", device), ...]`` for every device of every platform."""
    cl = opencl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    out: list[tuple[str, cl_t.Device]] = []
    for pi, p in enumerate(platforms):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        out.extend((f"{pi}:{di}", d) for di, d in enumerate(devs))
    return out


def describe_device(dev: Any) -> str:
    cl = opencl()
    kind = cl.device_type.to_string(dev.type)
    return f"{dev.name.strip()} [{kind}, {dev.platform.name.strip()}]"


def choose_device(spec: str | None = None) -> cl_t.Device:
    cl = opencl()
    devices = list_devices()
    if not devices:
        raise UgviewError(INSTALL_HINT)
    spec = spec if spec is not None else os.environ.get("UGVIEW_CL_DEVICE")
    if spec:
        for key, d in devices:
            if spec == key or spec.lower() in d.name.lower() or spec.lower() in d.platform.name.lower():
                return d
        raise UgviewError(f"UGVIEW_CL_DEVICE={spec!r} matches no OpenCL device; "
                          f"'ugview devices' lists them")
    gpus = [d for _, d in devices if d.type & cl.device_type.GPU]
    return gpus[0] if gpus else devices[0][1]


def default_variant(dev: Any) -> str:
    """The kernel variant a device gets without ``UGVIEW_CL_VARIANT``: ``cpu`` on CPU devices."""
    return "cpu" if dev.type & opencl().device_type.CPU else "gpu"


def variant_from_env(value: str | None = None) -> str | None:
    """``UGVIEW_CL_VARIANT`` checked: ``cpu``, ``gpu``, or None (chosen from the device)."""
    v = os.environ.get("UGVIEW_CL_VARIANT") if value is None else value
    v = (v or "").strip().lower()
    if not v or v == "auto":
        return None
    if v not in VARIANTS:
        raise UgviewError(f"UGVIEW_CL_VARIANT={v!r}: use cpu or gpu (or leave it unset)")
    return v


@dataclass
class DeviceCounters:
    """Launches and bytes moved between host and device, since the runtime was made.

    A render takes a :meth:`snapshot` when it starts and reports :meth:`since` it.
    Increments happen under the GIL (one ``+=`` per call), so threads may share it.
    """

    launches: int = 0
    bytes_to_device: int = 0
    bytes_from_device: int = 0
    device_bytes_allocated: int = 0  # summed sizes of the buffers created (an upper bound of the peak)

    def snapshot(self) -> tuple[int, ...]:
        return self.launches, self.bytes_to_device, self.bytes_from_device, self.device_bytes_allocated

    def since(self, snap: tuple[int, ...]) -> dict[str, int]:
        return {"launches": self.launches - snap[0], "bytes_to_device": self.bytes_to_device - snap[1],
                "bytes_from_device": self.bytes_from_device - snap[2],
                "device_bytes_allocated": self.device_bytes_allocated - snap[3]}


@dataclass
class Runtime:
    """A context and queue on one device, with its built programs and kernels."""

    device: cl_t.Device
    context: cl_t.Context
    queue: cl_t.CommandQueue
    variant: str = "cpu"  # the kernel variant: see the module docstring
    counters: DeviceCounters = field(default_factory=DeviceCounters)
    _programs: dict = field(default_factory=dict)
    _kernels: dict = field(default_factory=dict)
    _resident: dict = field(default_factory=dict)  # resident(): key -> (buffer, weakref or None)
    _copy_queue: cl_t.CommandQueue | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def name(self) -> str:
        return describe_device(self.device)

    @property
    def is_cpu(self) -> bool:
        """The device is a CPU (its memory is process memory). Which kernel variant runs is
        :attr:`variant`, which ``UGVIEW_CL_VARIANT`` may set against the device's kind."""
        return bool(self.device.type & opencl().device_type.CPU)

    @property
    def serial(self) -> bool:
        """The cpu variant: work-groups of one work item."""
        return self.variant == "cpu"

    @property
    def local_size(self) -> int:
        """Work-group size of the sweep kernels in this variant."""
        return 1 if self.serial else GPU_LOCAL

    @property
    def global_mem(self) -> int:
        return int(self.device.global_mem_size)

    @property
    def max_alloc(self) -> int:
        return int(self.device.max_mem_alloc_size)

    # ------------------------------------------------------------ counted device traffic
    def write(self, buf: cl_t.Buffer, host: np.ndarray, is_blocking: bool = True,
              queue: cl_t.CommandQueue | None = None, **kw: Any) -> cl_t.Event:
        """Copy ``host`` to the device buffer ``buf`` (counted; ``enqueue_copy``'s keywords), on
        ``queue`` (default: the runtime's queue)."""
        self.counters.bytes_to_device += int(host.nbytes)
        return opencl().enqueue_copy(queue or self.queue, buf, host, is_blocking=is_blocking, **kw)

    @property
    def copy_queue(self) -> cl_t.CommandQueue:
        """A second queue for uploads, so a copy can run beside a kernel (the gpu variant): a
        launch that needs the copy waits for its event."""
        with self._lock:
            q = self._copy_queue
            if q is None:
                q = self._copy_queue = opencl().CommandQueue(self.context, self.device)
            return q

    def read(self, host: np.ndarray, buf: cl_t.Buffer, is_blocking: bool = True, **kw: Any) -> cl_t.Event:
        """Copy the device buffer ``buf`` into ``host`` (counted; ``enqueue_copy``'s keywords)."""
        self.counters.bytes_from_device += int(host.nbytes)
        return opencl().enqueue_copy(self.queue, host, buf, is_blocking=is_blocking, **kw)

    def launch(self, kernel: cl_t.Kernel, global_size: tuple[int, ...], local_size: tuple[int, ...] | None,
               *args: Any, wait_for: Sequence[cl_t.Event] | None = None) -> cl_t.Event:
        """Enqueue ``kernel`` (with ``args`` set first if given; counted)."""
        cl = opencl()
        self.counters.launches += 1
        if args:
            kernel.set_args(*args)
        try:
            return cl.enqueue_nd_range_kernel(self.queue, kernel, global_size, local_size, wait_for=wait_for)
        except cl.Error as e:  # drivers may allocate buffers lazily, at their first use
            if _out_of_memory(e):
                raise DeviceMemoryError(f"{self.name} ran out of memory for a kernel launch") from None
            raise

    def buffer(self, nbytes: int, flags: Any = None, host: np.ndarray | None = None) -> cl_t.Buffer:
        """A device buffer; with ``host`` it is created holding a copy of it (counted). Allocation
        failures (a GPU's memory full) become :class:`DeviceMemoryError`."""
        cl = opencl()
        mf = cl.mem_flags
        flags = mf.READ_WRITE if flags is None else flags
        self.counters.device_bytes_allocated += int(host.nbytes if host is not None else nbytes)
        size = int(host.nbytes if host is not None else nbytes)
        if size > self.max_alloc:
            raise DeviceMemoryError(f"a buffer of {size >> 20} MiB is over the largest {self.name} allocates "
                                    f"({self.max_alloc >> 20} MiB)")
        try:
            if host is not None:
                self.counters.bytes_to_device += int(host.nbytes)
                return cl.Buffer(self.context, flags | mf.COPY_HOST_PTR, hostbuf=host)
            return cl.Buffer(self.context, flags, max(int(nbytes), 1))
        except cl.Error as e:
            if _out_of_memory(e):
                raise DeviceMemoryError(f"could not allocate {size >> 20} MiB on {self.name}") from None
            raise

    def resident(self, name: str, source: np.ndarray, make: Callable[[], np.ndarray] | None = None) -> cl_t.Buffer:
        """A read-only device copy of ``source`` (or of ``make()``, derived from it) kept across
        renders: the transfer-function table, and in the gpu variant the mesh's cells, so a new
        camera re-renders without re-uploading what does not depend on it.

        Arrays up to :data:`RESIDENT_DIGEST_BYTES` are keyed by their bytes; larger ones by
        identity (the mesh's own arrays, which nothing changes in place), and only in the gpu
        variant: in the cpu variant a device buffer is process memory that the ``--memory`` budget
        counts, so large arrays are uploaded per render as before. At most
        :data:`RESIDENT_ENTRIES` copies are kept, least recently used first out."""
        big = source.nbytes > RESIDENT_DIGEST_BYTES
        if big and self.serial:
            host = make() if make is not None else source
            return self.buffer(host.nbytes, opencl().mem_flags.READ_ONLY, host=np.ascontiguousarray(host))
        if big:
            key: tuple = (name, id(source), source.__array_interface__["data"][0], source.nbytes)
        else:
            key = (name, hashlib.blake2b(np.ascontiguousarray(source).data, digest_size=16).digest())
        with self._lock:
            hit = self._resident.pop(key, None)
            if hit is not None and (hit[1] is None or hit[1]() is source):
                self._resident[key] = hit
                return hit[0]
        host = np.ascontiguousarray(make() if make is not None else source)
        buf = self.buffer(host.nbytes, opencl().mem_flags.READ_ONLY, host=host)
        with self._lock:
            self._resident[key] = (buf, weakref.ref(source) if big else None)
            while len(self._resident) > RESIDENT_ENTRIES:
                self._resident.pop(next(iter(self._resident)))
        return buf

    def pinned(self, shape: tuple[int, ...] | int, dtype: Any) -> np.ndarray:
        """A host array for fast transfers: on a GPU, memory the driver allocated
        (``ALLOC_HOST_PTR``, pinned by most drivers) and mapped; on a CPU device a plain array
        (its buffers are process memory already)."""
        if self.is_cpu:
            return np.empty(shape, dtype)
        cl = opencl()
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        buf = cl.Buffer(self.context, cl.mem_flags.READ_WRITE | cl.mem_flags.ALLOC_HOST_PTR, max(n, 1))
        arr, _ev = cl.enqueue_map_buffer(self.queue, buf, cl.map_flags.READ | cl.map_flags.WRITE, 0,
                                         shape, dtype, is_blocking=True)
        return arr  # keeps ``buf`` alive through its base

    def program(self, name: str, defines: dict[str, object] | None = None) -> cl_t.Program:
        """Build ``kernels/<name>.cl`` once for these defines."""
        cl = opencl()
        key = (name, tuple(sorted((defines or {}).items())))
        with self._lock:
            prg = self._programs.get(key)
            if prg is None:
                src = (kernels_dir() / f"{name}.cl").read_text()
                opts = [f"-I{kernels_dir()}"] + [f"-D{k}={v}" for k, v in sorted((defines or {}).items())]
                try:
                    with deferred_signals(), quiet_compiler_noise():  # no stray "1 error generated."
                        prg = cl.Program(self.context, src).build(options=opts)
                except cl.RuntimeError as e:
                    raise RuntimeError(f"OpenCL build of kernels/{name}.cl failed:\n{e}") from None
                self._programs[key] = prg
            return prg

    def built(self, name: str, defines: dict[str, object] | None = None) -> bool:
        """Whether ``kernels/<name>.cl`` is built for these defines in this runtime already."""
        with self._lock:
            return (name, tuple(sorted((defines or {}).items()))) in self._programs

    def kernel(self, program: str, kernel: str, defines: dict[str, object] | None = None) -> cl_t.Kernel:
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


def note_device(stats: Any, rt: Runtime, since: tuple[int, ...], local_size: int | None = None) -> None:
    """Write the device, the kernel variant, the work-group size (``local_size``, else the sweep
    kernels' in this variant) and the launches and bytes moved since the ``rt.counters.snapshot()``
    ``since`` into ``stats`` (a RenderStats or a dict)."""
    if stats is None:
        return
    stats["cl_device"] = rt.name
    stats["cl_variant"] = rt.variant
    stats["cl_local_size"] = rt.local_size if local_size is None else int(local_size)
    for k, v in rt.counters.since(since).items():
        stats[k] = v


class DeviceMemoryError(UgviewError):
    """The device could not allocate a buffer: the renderer falls back (fewer tiles in flight,
    smaller batches) or says what to change (``--method ooc``, a smaller ``--tile``)."""


def _out_of_memory(e: Any) -> bool:
    cl = opencl()
    codes = {cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE, cl.status_code.OUT_OF_RESOURCES,
             cl.status_code.OUT_OF_HOST_MEMORY, cl.status_code.INVALID_BUFFER_SIZE}
    code = getattr(e, "code", None)
    if code is None and e.args:
        code = getattr(e.args[0], "code", None)
    return code in codes or isinstance(e, cl.MemoryError)


@cache
def _runtime_for(spec: str | None, variant: str | None) -> Runtime:
    cl = opencl()
    dev = choose_device(spec)
    ctx = cl.Context([dev])
    return Runtime(device=dev, context=ctx, queue=cl.CommandQueue(ctx), variant=variant or default_variant(dev))


_runtime_lock = threading.Lock()


def get_runtime(spec: str | None = None, variant: str | None = None) -> Runtime:
    """The process-wide runtime for the chosen device and kernel variant (see module docstring):
    ``UGVIEW_CL_DEVICE`` and ``UGVIEW_CL_VARIANT`` unless given."""
    v = variant_from_env(variant)
    with _runtime_lock:
        return _runtime_for(spec if spec is not None else os.environ.get("UGVIEW_CL_DEVICE"), v)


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
    with deferred_signals():  # the thread (and the driver's threads) never take SIGINT / SIGTERM
        t.start()
    return t
