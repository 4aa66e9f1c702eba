"""``slc2 synth``: generate the built-in synthetic RGB-D world (Replica layout + semantics + GT mesh)."""

from __future__ import annotations

import re
import sys
import time
from dataclasses import replace

from . import CLIError
from .checks import check_memory, check_out_dir, check_range


def register(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="generate a synthetic RGB-D sequence with semantics and loops",
        description="Generate a deterministic indoor scene and a looping RGB-D sequence through it, written in "
        "the Replica layout (results/, traj.txt) plus semantic/, mesh.ply and scene.json.",
    )
    p.add_argument("--out", required=True, help="output folder (must not exist unless --force)")
    p.add_argument("--scenario", default="default", choices=["default", "multiroom", "multiroom-twin"],
                   help="a named benchmark world (README, 'Benchmark scenarios'): default (2 rooms, a loop in the "
                   "first, no noise, 300 frames), multiroom (3 differently furnished rooms, a 1977-frame tour that "
                   "leaves its start and comes back, the realistic sensor, revisits.json) or multiroom-twin (the "
                   "same through identical rooms); --seed, --size, --noise and --frames apply on top "
                   "(--frames N: the tour's first N frames)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes; default 0)")
    p.add_argument("--rooms", type=int, default=None,
                   help="number of rooms joined by doorways (default 2; not with a multiroom scenario)")
    p.add_argument("--frames", type=int, default=None,
                   help="number of frames (default 300, or a scenario's whole tour)")
    p.add_argument("--layout", default=None, choices=["default", "twin"],
                   help="default: rooms furnished differently; twin: every room an identical copy of the first "
                   "(furniture, materials, textures) and the camera walks the whole row, room after room, at the "
                   "speed that fits --frames (the hardest case for false loop closures; needs --rooms >= 2)")
    p.add_argument("--size", default="320x240", help="image size WxH (default 320x240)")
    p.add_argument("--noise", default=None,
                   help="sensor noise: a preset (none, light, kinect, realistic) or key=value pairs among "
                   "depth_sigma, holes, grazing_deg, color_sigma, max_depth, depth_step, edge_holes, motion_blur, "
                   "exposure, e.g. 'depth_sigma=1,holes=0.01' (default none; realistic in the multiroom "
                   "scenarios; README's 'Sensor model' gives each parameter's source)")
    p.add_argument("--second-pass", action="store_true",
                   help="walk the loop, turn around smoothly, and walk it back looking the other way")
    p.add_argument("--speed", type=float, default=None,
                   help="most camera motion between two frames, m, in (0, 0.5] (default 0.015: handheld at 30 Hz; "
                   "0.08 with --fast)")
    p.add_argument("--turn-rate", type=float, default=None,
                   help="most camera rotation between two frames, degrees, in (0, 45] (default 1.5; 10 with --fast)")
    p.add_argument("--fast", action="store_true",
                   help="fast-motion stress test: --speed 0.08 --turn-rate 10 unless given")
    p.add_argument("--ssaa", type=int, default=1, help="colour supersampling per axis (default 1)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def parse_noise(text: str):
    """A preset name or ``key=value,...`` into a SensorNoise; CLIError naming a bad key or value."""
    from dataclasses import fields

    from ..data.synth import PRESETS, SensorNoise

    if text in PRESETS:
        return PRESETS[text]
    known = {f.name for f in fields(SensorNoise)}
    vals = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise CLIError(f"--noise: {item!r} is neither a preset ({', '.join(PRESETS)}) nor key=value")
        if key not in known:
            raise CLIError(f"--noise: unknown key {key!r} (known: {', '.join(sorted(known))})")
        try:
            vals[key] = float(value)
        except ValueError:
            raise CLIError(f"--noise: {key}={value!r} is not a number") from None
    from ..data.synth.render import noise_problem

    noise = SensorNoise(**vals)
    problem = noise_problem(noise)
    if problem:
        raise CLIError(f"--noise: {problem}")
    return noise


def check_resources(cfg, out: str) -> None:
    """Refuse a request whose estimated peak memory or output size exceeds what the machine has free, before
    anything is allocated or written."""
    import shutil
    from pathlib import Path

    from ..data.synth.writer import estimate_disk_bytes, estimate_memory_bytes

    check_memory(f"--rooms {cfg.rooms} --size {cfg.width}x{cfg.height} --ssaa {cfg.ssaa} --frames {cfg.frames}",
                 estimate_memory_bytes(cfg), "use fewer rooms, a smaller --size or a lower --ssaa")
    base = Path(out).absolute()
    while not base.exists():
        base = base.parent
    disk, room = estimate_disk_bytes(cfg), shutil.disk_usage(base).free
    if disk > room:
        raise CLIError(f"--frames {cfg.frames} --size {cfg.width}x{cfg.height} writes about {disk / 1e9:.1f} GB, "
                       f"{room / 1e9:.1f} GB is free under {base}")


def run(args) -> int:
    from pathlib import Path

    from ..data.synth import SynthConfig, synthesize
    from ..data.synth.path import FAST, HANDHELD

    motion = dict(FAST if args.fast else HANDHELD)
    for key, opt, value, top in (("speed", "--speed", args.speed, 0.5), ("turn_rate_deg", "--turn-rate",
                                                                        args.turn_rate, 45.0)):
        if value is not None:
            if not 0.0 < value <= top:
                raise CLIError(f"{opt}: must be in (0, {top:g}] per frame, got {value}")
            motion[key] = value
    m = re.fullmatch(r"(\d+)[xX](\d+)", args.size.strip())
    if not m:
        raise CLIError(f"--size: expected WxH such as 320x240, got {args.size!r}")
    width, height = int(m.group(1)), int(m.group(2))
    if width < 8 or height < 8:
        raise CLIError(f"--size: width and height must be >= 8, got {width}x{height}")
    check_range("--seed", args.seed, 0)
    if args.rooms is not None:
        check_range("--rooms", args.rooms, 1)
    if args.frames is not None:
        check_range("--frames", args.frames, 2)
    check_range("--ssaa", args.ssaa, 1)
    from ..data.synth import SceneLayout
    from ..data.synth.scenarios import scenario_config

    if args.scenario != "default":
        for opt, given in (("--rooms", args.rooms is not None), ("--layout", args.layout is not None),
                           ("--second-pass", args.second_pass)):
            if given:
                raise CLIError(f"{opt}: the {args.scenario} scenario sets its own rooms and path; leave {opt} out "
                               "or use --scenario default")
        base = scenario_config(args.scenario, **motion)  # the whole tour at these motion caps
        if args.frames is not None and args.frames > base.frames:
            raise CLIError(f"--frames: the {args.scenario} tour is {base.frames} frames long (--frames N takes "
                           f"its first N), got {args.frames}")
        cfg = replace(base, seed=args.seed, width=width, height=height, ssaa=args.ssaa,
                      frames=base.frames if args.frames is None else args.frames,
                      noise=base.noise if args.noise is None else parse_noise(args.noise))
    else:
        rooms = 2 if args.rooms is None else args.rooms
        if args.layout == "twin" and rooms < 2:
            raise CLIError(f"--layout twin: needs --rooms >= 2, got {rooms}")
        cfg = SynthConfig(layout=SceneLayout(twin=args.layout == "twin"), seed=args.seed, rooms=rooms,
                          frames=300 if args.frames is None else args.frames, width=width, height=height,
                          noise=parse_noise("none" if args.noise is None else args.noise),
                          second_pass=args.second_pass, ssaa=args.ssaa, **motion)
    try:
        cfg.validate()
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    check_out_dir(args.out, "--out", replace=args.force)
    check_resources(cfg, args.out)
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        synthesize(out, cfg, overwrite=args.force, quiet=args.quiet)
    except OSError as exc:
        raise CLIError(f"cannot write {out}: {exc}") from None
    if not args.quiet:
        print(f"slc2 synth: wrote {cfg.frames} frames to {out} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
