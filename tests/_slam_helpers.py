"""Shared by the SLAM test files (not a test module): a small run budget and a dataset wrapper whose
ground-truth accesses raise (the GT-leak tests of the SLAM, the loop layer and the latent loop-detection method)."""

from __future__ import annotations

# Small and fast, still the cpu preset's method, with BA every 5th frame (the preset's is every frame): one BA
# iteration a frame leaves these short runs' maps too coarse for what the tests check.
FAST = {"mapping": {"first_iters": 60, "iters": 5, "map_every": 5, "rays": 512, "current_rays": 128},
        "tracking": {"iters": 10, "extra_iters": 8, "rays": 192}, "mesh": {"voxel_size": 0.08},
        "field": {"voxel_size": 0.04}}

# For tests of a run's rules and files (exit codes, folders, resume), not of its accuracy: the least work that
# still tracks, maps and takes keyframes with the cpu preset's method.
RULES = {**FAST, "mapping": {**FAST["mapping"], "first_iters": 10, "iters": 2},
         "tracking": {"iters": 3, "extra_iters": 0, "rays": 128}}


class GuardedInfo:
    """A dataset's ``info`` whose ground-truth fields raise AssertionError naming ``who``: the GT mesh, which
    poses are invalid, format extras (the synthetic world's ``scene.json``) and, unless ``allow_bounds``
    (``--align-first-gt``: the run is in the dataset's frame), the scene bounds. Every other field passes."""

    GT_FIELDS = ("mesh_path", "invalid_poses", "extra", "bounds")

    def __init__(self, info, who: str, allow_bounds: bool):
        self._info, self._who, self._allow_bounds = info, who, allow_bounds

    def __getattr__(self, name):
        if name in self.GT_FIELDS and not (name == "bounds" and self._allow_bounds):
            raise AssertionError(f"{self._who} read info.{name} (ground truth)")
        return getattr(self._info, name)


class NoGT:
    """Wraps a dataset; ``poses()``, every frame's ``pose`` and the GT fields of ``info`` (:class:`GuardedInfo`)
    raise AssertionError naming ``who``.

    ``allow_first``: frame 0's pose and the scene bounds may be read (``--align-first-gt``); ``first_reads``
    counts the pose reads.
    """

    def __init__(self, ds, allow_first: bool = False, who: str = "the SLAM"):
        self._ds, self.allow_first, self.first_reads, self.who = ds, allow_first, 0, who
        self.K, self.size = ds.K, ds.size
        self.info = GuardedInfo(ds.info, who, allow_bounds=allow_first)

    def __len__(self):
        return len(self._ds)

    def poses(self):
        raise AssertionError(f"{self.who} read ground-truth poses")

    def timestamps(self):
        return self._ds.timestamps()

    def source_index(self, i):
        return self._ds.source_index(i)

    def __getitem__(self, i):
        f = self._ds[i]
        guard = self

        class Guarded:
            def __getattr__(self, name):
                if name == "pose":
                    if guard.allow_first and f.index == 0:
                        guard.first_reads += 1
                        return f.pose
                    raise AssertionError(f"{guard.who} read the ground-truth pose of frame {f.index}")
                return getattr(f, name)

        return Guarded()
