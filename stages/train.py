"""Stage `train`: see :func:`pipeline.training.run_train`."""

from pipeline.stage_main import stage_main
from pipeline.training import run_train

if __name__ == "__main__":
    stage_main("train", run_train)
