"""The structs the kernels read are declared twice, as NumPy dtypes on the host and as C structs in
``kernels/*.cl``: both must describe the same bytes. The C declarations are read from the kernel
files (a regex), so a change on either side fails here.

Checked three ways: the C fields (names, types, order) are the dtype's; the OpenCL compiler lays
the dtype out as NumPy does (``pyopencl.tools.match_dtype_to_c_struct``); and the declaration
exactly as written in the kernel file, compiled on the device, has the dtype's ``sizeof`` and
``offsetof`` of every field. The flag and status values the host and the kernels exchange are
compared too.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from viewer.render import sweep
from viewer.render.mir_cache import RECORD

KERNELS = Path(__file__).resolve().parents[2] / "kernels"
CTYPES = {"int": "<i4", "uint": "<u4", "unsigned": "<u4", "unsigned int": "<u4", "float": "<f4",
          "long": "<i8", "ulong": "<u8", "short": "<i2", "ushort": "<u2", "char": "i1", "uchar": "u1"}
# mir_record names the u64 sort key's two little-endian halves: zkey (z bits), pixel
RECORD_C = np.dtype([("zkey", "<u4"), ("pixel", "<u4"), ("zb", "<f4"), ("sf", "<f4"), ("sb", "<f4")])

STRUCTS = [  # (kernel file, C struct name, the dtype the host writes)
    ("zsweep.cl", "zs_job", sweep.JOB_DTYPE),
    ("zsweep.cl", "zs_view", sweep.VIEW_DTYPE),
    ("mir_project.cl", "mir_record", RECORD_C),
    ("mir_sort.cl", "mir_record", RECORD_C),
    ("mir_composite.cl", "mir_record", RECORD_C),
]


def c_struct(file: str, name: str) -> str:
    """``typedef struct { ... } name;`` as written in ``kernels/<file>`` (comments removed)."""
    text = (KERNELS / file).read_text()
    m = re.search(r"typedef\s+struct\s*\{([^{}]*)\}\s*" + re.escape(name) + r"\s*;", text)
    assert m, f"kernels/{file} declares no 'typedef struct {{...}} {name};'"
    body = re.sub(r"//[^\n]*", "", re.sub(r"/\*.*?\*/", "", m.group(1), flags=re.S))
    return f"typedef struct {{{body}}} {name};"


def c_fields(decl: str) -> list[tuple[str, str]]:
    """[(field, NumPy type string)] of a struct declaration, in order (scalar members only)."""
    body = decl[decl.index("{") + 1:decl.rindex("}")]
    out = []
    for stmt in filter(None, (s.strip() for s in body.split(";"))):
        m = re.fullmatch(r"((?:unsigned\s+)?\w+)\s+(.+)", stmt)
        assert m, f"cannot read the member declaration {stmt!r}"
        ctype, names = " ".join(m.group(1).split()), m.group(2)
        assert ctype in CTYPES, f"member type {ctype!r} has no NumPy equivalent here"
        for n in names.split(","):
            n = n.strip()
            assert re.fullmatch(r"\w+", n), f"member {n!r}: only scalar members are handled"
            out.append((n, np.dtype(CTYPES[ctype]).str))
    return out


def dtype_fields(dt: np.dtype) -> list[tuple[str, str]]:
    return [(n, dt.fields[n][0].str) for n in sorted(dt.names, key=lambda n: dt.fields[n][1])]


@pytest.mark.parametrize("file,name,dt", STRUCTS, ids=[f"{f}:{n}" for f, n, _ in STRUCTS])
def test_the_c_struct_declares_the_dtypes_fields(file, name, dt):
    assert c_fields(c_struct(file, name)) == dtype_fields(dt)


def test_the_record_dtype_is_the_c_records_bytes():
    """RECORD's u64 key is mir_record's (zkey, pixel) on a little-endian device: pixel << 32 | zkey."""
    assert RECORD.itemsize == RECORD_C.itemsize == 20
    for f in ("zb", "sf", "sb"):
        assert RECORD.fields[f] == RECORD_C.fields[f]
    rec = np.zeros(3, RECORD)
    rec["key"] = (np.array([7, 1, 123456], np.uint64) << np.uint64(32)) | np.array([5, 0xFFFFFFFF, 9], np.uint64)
    as_c = rec.view(RECORD_C)
    assert as_c["pixel"].tolist() == [7, 1, 123456] and as_c["zkey"].tolist() == [5, 0xFFFFFFFF, 9]


def test_flags_and_status_codes_agree():
    text = (KERNELS / "zsweep.cl").read_text()
    defines = {k: int(v) for k, v in re.findall(r"#define\s+(ZS_\w+)\s+(\d+)\b", text)}
    assert (defines["ZS_RESET"], defines["ZS_FINAL"], defines["ZS_GROW"]) == (sweep.RESET, sweep.FINAL, sweep.GROW)


@pytest.fixture(scope="module")
def device():
    pytest.importorskip("pyopencl")
    from viewer.render.cl import get_runtime

    rt = get_runtime()
    if not rt.device.endian_little:
        pytest.skip("a big-endian device: the files' little-endian records are not its layout")
    return rt


@pytest.mark.parametrize("file,name,dt", STRUCTS, ids=[f"{f}:{n}" for f, n, _ in STRUCTS])
def test_the_device_lays_out_the_dtype_as_numpy_does(device, file, name, dt):
    from pyopencl.tools import match_dtype_to_c_struct

    matched, c_decl = match_dtype_to_c_struct(device.device, name, dt, device.context)
    assert matched == dt, f"{name}: the OpenCL compiler pads it as {matched}, NumPy as {dt}"
    assert c_fields(c_decl) == c_fields(c_struct(file, name))


@pytest.mark.parametrize("file,name,dt", STRUCTS, ids=[f"{f}:{n}" for f, n, _ in STRUCTS])
def test_the_kernel_files_declaration_has_the_dtypes_sizes_and_offsets(device, file, name, dt):
    import pyopencl as cl

    fields = [n for n, _ in dtype_fields(dt)]
    offsets = "\n".join(f"    out[{i + 1}] = (uint)((__local char *)&d.{f} - (__local char *)&d);"
                        for i, f in enumerate(fields))
    src = (f"{c_struct(file, name)}\n__kernel void layout(__global uint *out) {{\n"
           f"    __local {name} d;\n    out[0] = sizeof({name});\n{offsets}\n}}\n")
    prg = cl.Program(device.context, src).build()
    got = np.zeros(1 + len(fields), np.uint32)
    buf = cl.Buffer(device.context, cl.mem_flags.WRITE_ONLY, got.nbytes)
    prg.layout(device.queue, (1,), (1,), buf)
    cl.enqueue_copy(device.queue, got, buf)
    assert int(got[0]) == dt.itemsize, f"sizeof({name}) is {got[0]} on the device, the dtype's {dt.itemsize}"
    assert [int(x) for x in got[1:]] == [dt.fields[f][1] for f in fields]
