"""LBC training: PPO teacher with privileged observations, DAgger student (docs/lbc_training.md).

Nothing heavy is imported here; `python -m training.lbc.cli train ...` is the entry point.
"""
