"""Stage `smooth`: see :func:`pipeline.dataset.run_smooth`."""

from pipeline.dataset import run_smooth
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("smooth", run_smooth)
