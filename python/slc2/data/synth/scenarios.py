"""Named, reproducible benchmark worlds for ``slc2 synth --scenario NAME``.

- ``default``: today's default scene (2 rooms, the loop of :mod:`.path`, no sensor noise, 300 frames): the
  tests and the demo.
- ``multiroom``: a drift benchmark with ScanNet's structure. Three rooms in a row (4 x 3.6 m each, joined by
  1.2 m doorways; a living room, a bedroom and a dining room, each furnished from its own template, with
  furniture on the short walls too), the realistic sensor (``--noise realistic``: README's "Sensor model") and
  an 1821-frame tour (:mod:`.tour`): from x = 3 m in the first room west to its end wall, out to the third room
  and back (ring 1, to x = 9 m), then a short ring in the first room (to x = 3.2 m), ending beside the start.
  Most of the walk sees none of the start's surfaces; the 2503 revisit pairs come at lags of 325-675,
  1200-1465 and 1730-1820 frames. ``revisits.json`` lists every GT revisit pair.
- ``multiroom-twin``: the same tour through three identical rooms (the same furniture, placement, materials
  and textures in each; the end walls and doorways alone tell them apart): for false loops.

``--seed``, ``--size``, ``--noise`` and ``--frames`` (the tour's first N frames) apply on top of a scenario.
"""

from __future__ import annotations

from dataclasses import replace

from .scene import SceneLayout
from .writer import SynthConfig

#: ring east ends (m) and lane half-widths (m) of the multi-room tour, in walking order
_RINGS, _LANES = (9.0, 3.2), (0.4, 0.3)

SCENARIOS = {
    "default": SynthConfig(scenario="default"),
    "multiroom": SynthConfig(rooms=3, layout=SceneLayout(rooms=3, templates=3, short_walls=True), noise="realistic",
                             tour_rings=_RINGS, tour_lanes=_LANES, scenario="multiroom"),
    "multiroom-twin": SynthConfig(rooms=3, layout=SceneLayout(rooms=3, twin=True, short_walls=True), noise="realistic",
                                  tour_rings=_RINGS, tour_lanes=_LANES, scenario="multiroom-twin"),
}


def scenario_config(name: str, **overrides) -> SynthConfig:
    """The :class:`SynthConfig` of scenario ``name`` with ``overrides`` (``seed``, ``frames``, ``width``,
    ``speed``, ...) applied; a tour's ``frames`` defaults to the whole tour. KeyError naming the known
    scenarios."""
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    cfg = replace(SCENARIOS[name], **overrides)
    if cfg.tour_rings and "frames" not in overrides:
        from .writer import scene_and_path

        cfg = replace(cfg, frames=len(scene_and_path(cfg, scene=False)[1]))
    return cfg
