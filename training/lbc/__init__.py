"""LBC training: PPO teacher with privileged observations, DAgger student (docs/lbc_training.md).

Nothing heavy is imported here; `htd train lbc ...` (training/lbc/cli.py) is the entry point.
"""
