"""Stage `midpoints`: see :func:`pipeline.dataset.run_midpoints`."""

from pipeline.dataset import run_midpoints
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("midpoints", run_midpoints)
