"""Stage `filter`: see :func:`pipeline.dataset.run_filter`."""

from pipeline.dataset import run_filter
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("filter", run_filter)
