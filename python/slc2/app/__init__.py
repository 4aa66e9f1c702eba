"""The application around the system: a whole ``slc2 run`` job (pipeline.py: the dataset loop, output files,
checkpoints, progress, metrics after the run), the loop-closure outputs of a finished run, the HTML report,
the rerun viewer and sweeps of runs on Ray. Imports the system (slam/) and the judge (eval/); neither imports it.
"""
