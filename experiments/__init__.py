"""One runnable module per thesis experiment: ``python -m experiments.NAME [--quick] [--out DIR]``."""

__all__: list[str] = []
