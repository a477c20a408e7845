"""One module per stage, which is the stage: `python -m stages.NAME` is its cmd in dvc.yaml."""
