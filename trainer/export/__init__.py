"""Exports of the training datasets to other stacks' formats (docs/TRAINING.md, "LeRobot export"):
`trainer.export.lerobot.export_lerobot` (parquet + mp4 through `trainer.export.video`). Kept free of
imports so that `dexwild --help` stays quick."""
