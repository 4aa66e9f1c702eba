"""``slc2 convert``: any readable RGB-D dataset into slc2's own folder layout (``--kind folder``)."""

from __future__ import annotations

import sys
import time


def register(sub) -> None:
    p = sub.add_parser(
        "convert",
        help="convert an RGB-D dataset into slc2's own folder layout",
        description="Read a dataset (7-Scenes, Replica, ScanNet, TUM, slc2 synth output, or a folder in slc2's "
        "layout) and write it as color/*.png, depth/*.png (16-bit, the source's depth scale), intrinsics.json, "
        "timestamps.txt, and where the source has them semantic/*.png, poses.txt (ground truth) and mesh.ply. "
        "The output is written into a temp folder and renamed at the end: an interrupted conversion leaves "
        "nothing at --out. The result is also the example of the layout for one's own recordings (README: "
        "'Run on your own RGB-D data').",
    )
    p.add_argument("src", metavar="SRC", help="dataset folder")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must not exist)")
    p.add_argument("--kind", default=None, help="reader of SRC (7scenes, replica, scannet, tum, folder); default: detected")
    p.add_argument("--frames", metavar="A:B", default=None,
                   help="convert frames A (inclusive) to B (exclusive); A: or :B allowed (all)")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th frame (1)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from . import CLIError
    from ..data import DatasetError, open_dataset
    from ..data.folder import write_folder
    from .checks import check_out_dir, check_range
    from .run import parse_frames

    start, stop = parse_frames(args.frames)
    check_range("--stride", args.stride, 1)
    src, out = Path(args.src), Path(args.out)
    if not src.exists():
        raise CLIError(f"{src}: dataset folder not found")
    if out.exists():
        raise CLIError(f"--out: {out} already exists (choose a new folder)")
    check_out_dir(args.out, "--out")
    try:
        ds = open_dataset(src, kind=args.kind, start=start, stride=args.stride,
                          max_frames=None if stop is None else -(-(stop - start) // args.stride))
    except DatasetError as exc:
        raise CLIError(str(exc)) from None
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        if not args.quiet and (done % 100 == 0 or done == total):
            print(f"[slc2 convert] {done}/{total} frames", file=sys.stderr, flush=True)

    try:
        write_folder(ds, out, progress=progress)
    except DatasetError as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"{exc.filename or out}: {exc.strerror or exc}") from None
    if not args.quiet:
        print(f"slc2 convert: wrote {len(ds)} frames ({ds.size[1]}x{ds.size[0]}) of {ds.info.name} to {out} "
              f"in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
