"""Stage `evaluate`: see :func:`pipeline.evaluation.run_evaluate`."""

from pipeline.evaluation import run_evaluate
from pipeline.stage_main import stage_main

if __name__ == "__main__":
    stage_main("evaluate", run_evaluate)
