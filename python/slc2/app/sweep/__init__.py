"""``slc2 sweep``: a grid of runs (datasets x seeds x configs) on Ray, and its mean +- std summary.

spec.py (the SPEC file, validated), cell.py (one cell: ``slc2 run`` + evaluations in a child process,
written atomically), table.py (summary.json / summary.md), engine.py (Ray tasks and progress; the only
module that imports Ray).
"""
