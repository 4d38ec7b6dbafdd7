"""``ugview animate``: one frame per time step, or per orbit angle, as PNG frames or an MP4.

Each frame is what ``ugview render`` gives for the same input, ``--field``,
``--step``, camera, transfer function and size: steps go through the same
one-field selection files (:func:`viewer.render.dispatch.select_input`), so
a step rendered once is cached for the next run. One frame is in memory at a
time. Without ``--tf`` the default transfer function spans the field's range
over every step of the animation, so a colour means the same value in every
frame. MP4 needs the ``imageio-ffmpeg`` wheel (``pip install 'ugview[movie]'``),
which carries ffmpeg.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from viewer.cli import finite_float
from viewer.errors import UgviewError, install_warning_printer

MOVIE_EXTRA = "pip install 'ugview[movie]'"


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``animate``."""
    from viewer.commands.render import common_args

    p = sub.add_parser("animate", help="render every time step (or an orbit) to PNG frames or an MP4",
                       description="One frame per time step of a .ugm (--steps), or per angle of a camera "
                                   "orbit (--orbit), each equal to 'ugview render' of it.")
    p.add_argument("input", metavar="INPUT", help="a .ugm with steps (or any input render takes, for --orbit)")
    p.add_argument("--field", metavar="NAME", help="field of a .ugm (default: its default field)")
    p.add_argument("--steps", metavar="A:B", help="steps A to B-1 (either may be omitted; default: all)")
    p.add_argument("--orbit", type=finite_float, metavar="DEGREES",
                   help="turn the camera DEGREES in azimuth over --frames frames, at --step")
    p.add_argument("--frames", type=int, default=36, metavar="N", help="frames of an orbit (36)")
    p.add_argument("--step", type=int, default=None, metavar="I", help="the step an orbit shows (0)")
    p.add_argument("--method", default="auto", choices=("auto", "mir", "zsweep", "ooc"))
    p.add_argument("--camera", metavar="CAM.json", help="camera JSON (VTK semantics)")
    p.add_argument("--azimuth", type=finite_float, default=0.0, metavar="A", help="degrees, as vtkCamera.Azimuth")
    p.add_argument("--elevation", type=finite_float, default=0.0, metavar="E", help="degrees, as vtkCamera.Elevation")
    p.add_argument("--tf", metavar="TF.json", help="transfer function JSON (default: over every frame's range)")
    p.add_argument("--size", default=None, metavar="WxH", help="frame size (default 512x512)")
    p.add_argument("--fps", type=finite_float, default=10.0, metavar="F", help="MP4 frames a second (10)")
    common_args(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR|movie.mp4",
                   help="a folder for frame_0000.png ..., or an .mp4 file")
    p.set_defaults(func=cmd_animate)


def parse_steps(text: str | None, n_steps: int) -> list[int]:
    """``"A:B"`` (Python slice bounds, either optional) -> the step indices; all when None.

    Examples
    --------
    >>> parse_steps("1:3", 5), parse_steps(":2", 5), parse_steps(None, 3)
    ([1, 2], [0, 1], [0, 1, 2])
    """
    if text is None:
        return list(range(n_steps))
    m = re.fullmatch(r"\s*(-?\d+)?\s*:\s*(-?\d+)?\s*", text)
    if not m:
        raise UgviewError(f"--steps {text!r}: expected A:B, e.g. 0:10")
    a = int(m.group(1)) if m.group(1) else None
    b = int(m.group(2)) if m.group(2) else None
    steps = list(range(n_steps))[a:b]
    if not steps:
        raise UgviewError(f"--steps {text!r}: no step of 0..{n_steps - 1} in it")
    return steps


def _frames(args: argparse.Namespace) -> tuple[list[tuple[int | None, float]], Any]:
    """``[(step or None, extra azimuth)]`` and the .ugm reader's value ranges (or None)."""
    from viewer.io.container import detect_kind
    from viewer.io.ugm import UgmReader

    is_ugm = detect_kind(Path(args.input)) == "ugm" if Path(args.input).is_file() else False
    if args.orbit is not None:
        if args.steps is not None:
            raise UgviewError("give --steps or --orbit, not both")
        if args.frames < 1:
            raise UgviewError(f"--frames {args.frames}: must be at least 1")
        angles = [args.orbit * k / args.frames for k in range(args.frames)]
        return [(args.step, a) for a in angles], None
    if not is_ugm:
        raise UgviewError(f"{args.input}: --steps animates the steps of a .ugm; import the series "
                          "first (ugview import ... -o run.ugm), or give --orbit DEGREES")
    if args.step is not None:
        raise UgviewError("--step chooses the step of an --orbit; use --steps A:B for steps")
    with UgmReader(args.input) as r:
        r.select(args.field)
        steps = parse_steps(args.steps, r.n_steps)
        ranges = [r.value_range(args.field, s) for s in steps]
    return [(s, 0.0) for s in steps], (min(lo for lo, _ in ranges), max(hi for _, hi in ranges))


def _resolve(path: str, method: str, cache: str | None, memory: int, progress: bool
             ) -> tuple[str, dict[str, Any]]:
    """What ``render`` renders for ``path`` and its bounds and scalar range (an importable mesh
    is normalized into the cache once, as ``ugview render`` does)."""
    from viewer.render.dispatch import input_summary

    info = input_summary(path)
    if info["bounds"] is not None:
        return path, info
    from viewer.render.mir_cache import cache_folder, prepare_ugn

    ugn = prepare_ugn(path, cache_folder(cache), memory, progress=progress)
    u = input_summary(ugn)
    info.update(bounds=u["bounds"], scalar_range=u["scalar_range"], cells=u["cells"],
                points=u["cells"] // 5 + 4)
    return (str(ugn) if method == "mir" else path), info


class _Movie:
    """Frames into an MP4 through imageio-ffmpeg, written to a temporary renamed when whole."""

    def __init__(self, path: Path, width: int, height: int, fps: float) -> None:
        try:
            import imageio_ffmpeg
        except ImportError:
            raise UgviewError(f"{path}: writing MP4 needs the imageio-ffmpeg wheel: {MOVIE_EXTRA} "
                              "(or give a folder for PNG frames)") from None
        if width % 2 or height % 2:
            raise UgviewError(f"--size {width}x{height}: MP4 (H.264, yuv420p) needs an even width and height")
        from viewer.io.atomic import atomic_output

        self._ctx = atomic_output(path)
        tmp = self._ctx.__enter__()
        self._gen = imageio_ffmpeg.write_frames(str(tmp), (width, height), fps=fps, codec="libx264",
                                                pix_fmt_out="yuv420p", macro_block_size=1,
                                                output_params=["-f", "mp4"], ffmpeg_log_level="error")
        self._gen.send(None)

    def add(self, rgb: Any) -> None:
        self._gen.send(rgb)

    def close(self, ok: bool) -> None:
        import sys

        self._gen.close()
        if ok:
            self._ctx.__exit__(None, None, None)
        else:
            self._ctx.__exit__(*sys.exc_info())


def cmd_animate(args: argparse.Namespace) -> int:
    import numpy as np

    from viewer.commands.render import camera_of_args, parse_size, tf_of_args
    from viewer.io.atomic import check_outputs
    from viewer.progress import bar
    from viewer.render.dispatch import render, select_input
    from viewer.render.image import open_sink, to_rgb8

    install_warning_printer()
    w, h = parse_size(args.size) if args.size else (512, 512)
    out = Path(args.output)
    movie = out.suffix.lower() == ".mp4"
    check_outputs([("-o", out)] if movie else [], [args.input, args.camera, args.tf])
    if not movie:
        if out.exists() and not out.is_dir():
            raise UgviewError(f"{out}: is a file; give a folder for the frames, or an .mp4 name")
        out.mkdir(parents=True, exist_ok=True)
    frames, series_range = _frames(args)
    first = select_input(args.input, args.field, frames[0][0], None, args.cache)
    _, info = _resolve(first, args.method, args.cache, args.memory, progress=not args.quiet)
    if series_range is not None:
        info = dict(info, scalar_range=list(series_range))
    base = camera_of_args(args, {}, info["bounds"])
    tf = tf_of_args(args, {}, info)
    writer = _Movie(out, w, h, args.fps) if movie else None
    ok = False
    progress = bar(len(frames), "frames", unit="frame") if not args.quiet else None
    try:
        for k, (step, angle) in enumerate(frames):
            path = select_input(args.input, args.field, step, None, args.cache)
            target, hint = _resolve(path, args.method, args.cache, args.memory, progress=False)
            cam = base.copy()
            if angle:
                cam.azimuth(angle)
            if writer is None:
                sink = open_sink(out / f"frame_{k:04d}.png", w, h, tf.background)
                try:
                    render(target, cam, tf, w, h, method=args.method, memory=args.memory,
                           cache_dir=args.cache, sink=sink, hint=hint)
                except BaseException:
                    sink.abort()
                    raise
            else:
                image = render(target, cam, tf, w, h, method=args.method, memory=args.memory,
                               cache_dir=args.cache, hint=hint)
                assert image is not None  # no sink: the image comes back
                writer.add(np.ascontiguousarray(to_rgb8(image, tf.background)))
            if progress is not None:
                progress.update(1)
        ok = True
    finally:
        if progress is not None:
            progress.close()
        if writer is not None:
            writer.close(ok)
    if not args.quiet:
        print(f"wrote {out}: {len(frames)} frames, {w}x{h}")
    return 0
