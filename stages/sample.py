"""Stage `sample`: see :func:`pipeline.dataset.run_sample`."""

from pipeline.dataset import run_sample
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("sample", run_sample)
