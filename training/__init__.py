"""Training swept-volume predictors from factory stores (issue 5: not built yet).

Reads stores only through ``factory``'s read side (``factory.open_dataset``).
"""
