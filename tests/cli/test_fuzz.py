"""Property-based fuzzing (hypothesis) of what a user hands ugview (issue 11).

Over the command line's arguments, the JSON files (camera, transfer function, session) and
byte-level damage to every own format (.ugm, .ugn, .ugc, .mir), every run must end in exit 0
with a finite image, or exit 2 with exactly one ``ugview: error:`` line: never a traceback
(an exception escaping ``main`` fails the test), never a changed input. Fixed budget:
derandomized, a few dozen examples per property, in-process CLI calls on a tiny mesh.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from viewer.cli import main  # noqa: E402
from viewer.io.ugm import write_ugm  # noqa: E402
from viewer.preprocess.generate import demo_mesh  # noqa: E402

FUZZ = settings(max_examples=50, derandomize=True, deadline=None, database=None,
                suppress_health_check=list(HealthCheck))
TF = {"color": [[0, 0, 0, 1], [1, 1, 0, 0]], "opacity": [[0, 0], [1, 1]], "unit_distance": 0.5,
      "background": [0, 0, 0]}
CAMERA = {"position": [0.5, 0.5, 4.0], "focal_point": [0.5, 0.5, 0.5], "view_up": [0, 1, 0],
          "view_angle": 30, "parallel_projection": False, "parallel_scale": 1.0}


@pytest.fixture(scope="module")
def base() -> Path:
    d = Path(tempfile.mkdtemp(prefix="ugview-fuzz-"))
    write_ugm(d / "a.ugm", demo_mesh(300), source="fuzz")
    (d / "tf.json").write_text(json.dumps(TF))
    assert _run("normalize", d / "a.ugm", "-o", d / "a.ugn", "--quiet")[0] == 0
    assert _run("metacells", d / "a.ugm", "-o", d / "a.ugc", "--quiet")[0] == 0
    assert _run("render", d / "a.ugm", "--method", "mir", "--size", "16x16", "--cache", d / "cache",
                "-o", d / "m.npy", "--stats", d / "s.json", "--quiet")[0] == 0
    shutil.copy(json.loads((d / "s.json").read_text())["cache_entry"], d / "a.mir")
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _run(*args) -> tuple[int, list[str]]:
    """``main(args)`` in-process: (status, stderr lines); argparse's exit is status 2 too."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as e:  # argparse: usage line + "ugview CMD: error: ..."
            rc = e.code
            lines = err.getvalue().strip().splitlines()
            assert rc == 2 and lines and ": error: " in lines[-1], lines
            return rc, []
    return rc, err.getvalue().strip().splitlines()


def _check(rc: int, err: list[str], image: Path | None) -> None:
    assert "Traceback" not in "\n".join(err), err
    if rc == 0:
        if image is not None and image.suffix == ".npy":
            assert np.isfinite(np.load(image)).all()
        return
    assert rc == 2, (rc, err)
    if err:
        errors = [e for e in err if not e.startswith("ugview: warning:")]
        assert len(errors) == 1 and errors[0].startswith("ugview: error: "), err


@contextlib.contextmanager
def _scratch(base: Path, *names: str):
    d = Path(tempfile.mkdtemp(dir=base, prefix="ex-"))
    try:
        for n in names:
            shutil.copy(base / n, d / n)
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _unchanged(folder: Path, names: tuple[str, ...], before: dict[str, bytes]) -> None:
    for n in names:
        assert (folder / n).read_bytes() == before[n], f"{n} was changed"


# ------------------------------------------------------------------ CLI arguments
SIZES = st.one_of(st.sampled_from(["16x16", "8", "1x1", "0x4", "-3x3", "99999999999999999999x1", "3000000000x1",
                                   "20000000x1", "16x", "x16", " 12 x 9 ", "1e3x2", "16X8"]),
                  st.builds(lambda w, h: f"{w}x{h}", st.integers(-5, 40), st.integers(-5, 40)))
NUMBERS = st.one_of(st.sampled_from(["inf", "-inf", "nan", "1e400", "-0", "1e-400", "abc", ""]),
                    st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**6, 10**6).map(str))
MEMORY = st.sampled_from(["64M", "1", "1K", "1e400", "-5M", "0", "1.5G", "1e3M", "99999T", "2MiB", "M"])


@FUZZ
@given(size=SIZES, method=st.sampled_from(["auto", "mir", "zsweep", "ooc"]),
       extra=st.lists(st.tuples(st.sampled_from(["--tile", "--azimuth", "--elevation", "--memory"]),
                                st.one_of(NUMBERS, MEMORY)), max_size=3))
def test_fuzz_render_arguments(base, size, method, extra):
    with _scratch(base, "a.ugm") as d:
        before = {"a.ugm": (d / "a.ugm").read_bytes()}
        args = ["render", d / "a.ugm", "--size", size, "--method", method, "--cache", base / "cache",
                "-o", d / "o.npy", "--quiet"]
        args += [f"{opt}={val}" for opt, val in extra]  # "=": values such as -inf are not options
        rc, err = _run(*args)
        _check(rc, err, d / "o.npy")
        _unchanged(d, ("a.ugm",), before)


# ------------------------------------------------------------------ JSON files
JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(),
                              st.text(max_size=6)),
                    lambda kids: st.one_of(st.lists(kids, max_size=4),
                                           st.dictionaries(st.text(max_size=6), kids, max_size=4)),
                    max_leaves=12)
FLOAT_EDGE = st.sampled_from([0, -1, 1e-300, 1e39, 1e308, -1e39, 0.5, 1, 2, 3e38, "1", True, None, [], {}])


def _mutate(template: dict, key: str, value: object, drop: bool) -> dict:
    d = json.loads(json.dumps(template))
    if drop:
        d.pop(key, None)
    else:
        d[key] = value
    return d


def _json_text(doc: object) -> str:
    return json.dumps(doc, allow_nan=True)


@FUZZ
@given(which=st.sampled_from(["camera", "tf", "session"]), key=st.sampled_from(
    ["position", "focal_point", "view_up", "view_angle", "parallel_projection", "parallel_scale", "color",
     "opacity", "unit_distance", "background", "size", "input", "method", "camera", "transfer_function", "x"]),
       value=st.one_of(JSON, FLOAT_EDGE, st.lists(FLOAT_EDGE, max_size=4),
                       st.lists(st.lists(FLOAT_EDGE, max_size=5), max_size=3)),
       drop=st.booleans())
def test_fuzz_json_files(base, which, key, value, drop):
    template = {"camera": CAMERA, "tf": TF,
                "session": {"camera": CAMERA, "transfer_function": TF, "size": [12, 10], "method": "zsweep"}}[which]
    doc = _mutate(template, key, value, drop)
    with _scratch(base, "a.ugm") as d:
        (d / "f.json").write_text(_json_text(doc))
        names = ("a.ugm", "f.json")
        before = {n: (d / n).read_bytes() for n in names}
        opt = {"camera": "--camera", "tf": "--tf", "session": "--session"}[which]
        rc, err = _run("render", d / "a.ugm", opt, d / "f.json", "--size", "12x10", "--cache", base / "cache",
                       "-o", d / "o.npy", "--quiet")
        _check(rc, err, d / "o.npy")
        _unchanged(d, names, before)


@FUZZ
@given(raw=st.one_of(st.binary(max_size=64), st.text(max_size=40).map(str.encode),
                     st.integers(1, 5000).map(lambda n: b"[" * n + b"]" * n),
                     st.sampled_from([b"\xff\xfe{}", b"NaN", b'{"color": [[0, NaN, 0, 0]]}', b"\xef\xbb\xbf{}"])),
       which=st.sampled_from(["--camera", "--tf", "--session"]))
def test_fuzz_json_bytes(base, raw, which):
    with _scratch(base, "a.ugm") as d:
        (d / "f.json").write_bytes(raw)
        rc, err = _run("render", d / "a.ugm", which, d / "f.json", "--size", "8x8", "--cache", base / "cache",
                       "-o", d / "o.npy", "--quiet")
        _check(rc, err, d / "o.npy")
        assert (d / "f.json").read_bytes() == raw


# ------------------------------------------------------------------ own formats, damaged
def _consumer(kind: str, d: Path) -> list:
    out = ["-o", d / "o.npy", "--quiet"]
    return {"ugm": ["render", d / "x.ugm", "--size", "12x12", "--cache", d / "cache", *out],
            "ugn": ["render", d / "x.ugn", "--size", "12x12", "--cache", d / "cache", *out],
            "ugc": ["render", d / "x.ugc", "--size", "12x12", "--cache", d / "cache", *out],
            "mir": ["composite", d / "x.mir", "--tf", d / "tf.json", *out]}[kind]


@FUZZ
@given(kind=st.sampled_from(["ugm", "ugn", "ugc", "mir"]), where=st.floats(0, 1), flip=st.integers(1, 255),
       how=st.sampled_from(["flip", "flip", "flip", "truncate", "zero16"]), info=st.booleans())
def test_fuzz_damaged_own_files(base, kind, where, flip, how, info):
    with _scratch(base, f"a.{kind}", "tf.json") as d:
        data = bytearray((d / f"a.{kind}").read_bytes())
        at = min(len(data) - 1, int(where * len(data)))
        if how == "flip":
            data[at] ^= flip
        elif how == "truncate":
            data = data[:at]
        else:
            data[at:at + 16] = bytes(len(data[at:at + 16]))
        (d / f"x.{kind}").write_bytes(bytes(data))
        before = {f"x.{kind}": bytes(data)}
        args = ["info", d / f"x.{kind}"] if info and kind != "mir" else _consumer(kind, d)
        rc, err = _run(*args)
        _check(rc, err, d / "o.npy")
        _unchanged(d, (f"x.{kind}",), before)
