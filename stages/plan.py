"""Stage `plan`: see :func:`pipeline.dataset.run_plan`."""

from pipeline.dataset import run_plan
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("plan", run_plan)
