"""The paper's own loop detector as a method of the loop protocol (:mod:`slc2.eval.loops`): VLAD over the
hash-grid latent codes of a finished run's map (SLC2-SLAM, Ming et al., RA-L 2025).

For every keyframe the protocol shows it, the method takes the *run's* frame of the same dataset file (as the
SLAM saw it: its resolution, through the GT-free :class:`slc2.slam.frames.SLAMView`) and the run's
*estimated* pose of that frame (final state: keyframe poses after bundle adjustment and loop corrections,
other frames through their keyframe), then runs the loop layer's pipeline on the final map:

1. sampling regions from ``semantics_source`` (:func:`slc2.slam.loops.frame_labels`: SemNet's ``rendered``
   labels, the ``input`` masks, the label-free ``geometric`` segmentation, or ``random``: one region);
2. ``samples`` stratified valid-depth pixels (:func:`slc2.loop.detector.sample_frame`, seeded per frame as
   in the run), back-projected and moved to the world by the estimated pose;
3. the grid's codes at those points (:func:`slc2.loop.detector.query_descriptor`) aggregated by VLAD over a
   codebook fitted (:meth:`slc2.loop.detector.PlaceDatabase.update_codebook`) on the codes of the method's
   own place frames (``codebook_pixels``): the keyframes chosen by the protocol's greedy overlap rule
   (:func:`slc2.eval.loops.select_places`, threshold ``tau_place``) under the *estimated* poses;
4. score = minus the L2 distance of the unit VLAD vectors (the loop layer's retrieval order).

Ground truth never enters: frames come in without poses and the run's frames are read through its GT-free view.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

__all__ = ["LatentMethod", "LATENT_METHODS", "latent_source", "run_frame_positions"]

#: Seed offset of the codebook's own pixel draw (far from any run's ``seed * 1_000_003 + frame``).
CODEBOOK_DRAW_OFFSET = 1 << 40

#: Command-line names: ``latent`` uses the chosen semantics source, the others name theirs.
LATENT_METHODS = ("latent", "latent-random", "latent-rendered", "latent-input", "latent-geometric")


def latent_source(name: str, default: str) -> str:
    """The semantics source of a latent method name (``latent``: ``default``; ``latent-X``: ``X``)."""
    if name not in LATENT_METHODS:
        raise ValueError(f"unknown latent method {name!r} (choose from {', '.join(LATENT_METHODS)})")
    return default if name == "latent" else name.split("-", 1)[1]


def run_frame_positions(slam, run_ds) -> dict[int, int]:
    """``{dataset source index: position in slam.frame_ids}`` of every frame the run estimated."""
    return {int(run_ds.source_index(int(d))): i for i, d in enumerate(slam.frame_ids)}


class LatentMethod:
    """Latent-code VLAD retrieval of a finished run (module docstring).

    Args:
        slam: the run's SLAM restored from its final checkpoint (:func:`slc2.app.pipeline.load_run`).
        source: ``auto`` (``rendered`` when the map has SemNet, else ``geometric``), ``rendered``, ``input``,
            ``geometric`` or ``random``.
        name: the method's name in the results.
        loop: the loop settings (samples, codebook size, k-means, levels, ``tau_place``); default the run's.
        seed: seeds the pixel draws and the codebook's initial centres (default the run's seed, so the samples
            are those the run's loop layer drew for its keyframes).
        codebook_pixels: ``same`` (default, as the run's loop layer does): the codebook is fitted on the very
            samples the place frames are described with; ``fresh``: on a second, independent pixel draw of them.
            With ``same`` a place's codes sit in clusters whose centres are (at Lloyd's fixed point) means of its
            own codes, so its residual sums are ~0 and its intra-normalised VLAD is mostly noise: with a single
            place frame (the default synthetic scene) it lies ~1.41 (orthogonal) from every query, its revisits
            included. ``fresh`` moves that, but a second draw of the same frames gives nearly the same centres;
            both are measured in benchmarks/history/loop-detection.md (issue 15).

    Raises:
        ValueError: a source the run or its data cannot give (``rendered`` without SemNet, ``input`` without
            masks).
    """

    def __init__(self, slam, source: str = "auto", name: str = "latent", loop=None, seed: int | None = None,
                 codebook_pixels: str = "same") -> None:
        from ..loop.sampling import SOURCES
        from ..slam.loops import resolve_source

        if source not in SOURCES:
            raise ValueError(f"semantics source {source!r}: choose from {', '.join(SOURCES)}")
        self.slam, self.name = slam, name
        self.cfg = loop if loop is not None else slam.cfg.loop
        self.source = resolve_source(dataclasses.replace(self.cfg, semantics_source=source), slam.field.sem is not None)
        if self.source == "rendered" and slam.field.sem is None:
            raise ValueError("source 'rendered' needs SemNet and the run's map has none (its dataset has no "
                             "semantic masks); use geometric or random")
        if self.source == "input" and not slam.view.class_names:
            raise ValueError("source 'input' needs semantic masks and the dataset has none; use geometric or random")
        if codebook_pixels not in ("fresh", "same"):
            raise ValueError(f"codebook_pixels must be 'fresh' or 'same', got {codebook_pixels!r}")
        self.codebook_pixels = codebook_pixels
        self.seed = int(slam.seed if seed is None else seed)
        import torch  # here, not at the top: `slc2 eval loops` checks its options before torch loads

        self._poses = torch.from_numpy(slam.map_poses()).float()  # [N, 4, 4] c2w of every run frame, map frame (the codes')
        self._pos: dict[int, int] | None = None
        self._frames: dict[int, object] = {}  # run position -> FrameTensors (read once, in fit)
        # The geometric labels' frame: the run's own (up, first wall direction) where its loop layer kept them,
        # else computed the same way from the first keyframe (its depth and its current pose).
        if slam.loops is not None and slam.loops.up is not None:
            self._up, self._azimuth0 = slam.loops.up, float(slam.loops.azimuth0)
        else:
            from ..slam.loops import label_axes

            self._up, self._azimuth0 = label_axes(slam.kf_depths[0].numpy(), slam.view.K,
                                                  slam.kf_poses[0].double().numpy())
        self.centres: "torch.Tensor | None" = None
        self.place_positions: list[int] = []

    # ------------------------------------------------------------------ frames of the run
    def check_frames(self, frames: Sequence) -> None:
        """Raise ValueError naming the first protocol frame the run did not estimate."""
        if self._pos is None:
            self._pos = run_frame_positions(self.slam, self.slam.view)
        for f in frames:
            if int(f.source_index) not in self._pos:
                have = sorted(self._pos)
                span = f"frames {have[0]}-{have[-1]}" if have else "no frames"
                raise ValueError(f"frame {f.source_index} of the dataset (protocol frame {f.index}) was not "
                                 f"estimated by the run (it has {len(have)} frames, {span}); run it on the whole "
                                 "sequence, or limit the protocol with --max-frames")

    def _tensors(self, i: int):
        from ..slam.frames import to_tensors

        ft = self._frames.get(i)
        if ft is None:
            ft = to_tensors(self.slam.view[int(self.slam.frame_ids[i])], far=self.slam.cfg.sampling.far)
            self._frames[i] = ft
        return ft

    def _samples(self, i: int, draw: int = 0):
        """The stratified samples of run frame ``i``; ``draw`` 0 is the run's own draw (its seed), 1 a second,
        independent one (the codebook's training pixels)."""
        from ..loop.detector import sample_frame
        from ..slam.loops import frame_labels

        ft = self._tensors(i)
        pose = self._poses[i].double().numpy()
        labels = frame_labels(self.slam.field, ft, self.slam.view.K, pose, self.source, self._up, self._azimuth0)
        d = int(self.slam.frame_ids[i])
        seed = self.seed * 1_000_003 + d + draw * CODEBOOK_DRAW_OFFSET
        return sample_frame(ft.depth.cpu().numpy(), self.slam.view.K, labels, self.cfg, seed)

    # ------------------------------------------------------------------ LoopMethod
    def fit(self, frames: Sequence) -> None:
        """Read the run's frames of ``frames``, pick place frames under the estimated poses, fit the codebook
        on their codes in the final map."""
        from ..geometry.overlap import make_view
        from ..loop.detector import PlaceDatabase
        from .loops import select_places

        self.check_frames(frames)
        pos = [self._pos[int(f.source_index)] for f in frames]
        K = self.slam.view.K
        views = [make_view(self._tensors(i).depth.cpu().numpy(), K, self._poses[i].double().numpy(),
                           self.cfg.overlap_step) for i in pos]
        chosen = select_places(views, self.cfg.tau_place, self.cfg.depth_tol)
        del views
        self.place_positions = [pos[k] for k in chosen]
        db = PlaceDatabase()
        draw = 1 if self.codebook_pixels == "fresh" else 0
        for i in self.place_positions:
            db.add(i, int(self.slam.frame_ids[i]), self._samples(i, draw))
        db.update_codebook(self.slam.field, self._poses, self.cfg, self.seed + len(db))
        if db.centres is None:
            raise ValueError("latent: no place sample lies inside the map's bounds (codebook empty)")
        self.centres = db.centres

    def describe(self, frame) -> np.ndarray:
        """``float32 [K * D]`` unit VLAD vector of the run's frame at its estimated pose."""
        from ..loop.detector import query_descriptor

        if self.centres is None:
            raise ValueError(f"{self.name}: describe before fit")
        if frame.pose is not None:
            raise ValueError(f"{self.name}: frame {frame.index} carries a ground-truth pose; the protocol strips it")
        self.check_frames([frame])
        i = self._pos[int(frame.source_index)]
        return query_descriptor(self.slam.field, self._samples(i), self._poses[i], self.centres, self.cfg).numpy()

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray:
        """``[P]`` minus the L2 distance (nearest first, as the loop layer retrieves)."""
        return -np.linalg.norm(np.asarray(places, np.float64) - np.asarray(query, np.float64)[None], axis=1)
