"""The commands' runs: servo runs, collection, the paper's experiments, benchmarks.

The names of the files each kind of run writes live here, where the command line can check an
output folder before it loads Drake or torch.
"""

#: The files of a servo run's folder (an earlier run's are refused unless it is overwritten).
RUN_FILES = ("trajectory.csv", "summary.json", "deviations.png")
#: The files of ``pbts render``'s folder.
RENDER_FILES = ("raw.png", "tactile.png", "markers.csv")
