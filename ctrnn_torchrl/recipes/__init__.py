"""The recipes: the programs behind ``recipes/*.py``, importable from the package (the top floor: they use every other)."""
