"""The dataset factory: ``factory build`` and the read side of its Zarr stores.

    from factory import open_dataset
    ds = open_dataset("datasets/sawyer.zarr")
    grids = ds.occupancy_grids(slice(0, 8))      # (8, X, Y, Z) bool

Uses ``kernels`` and ``robots``; ``training`` reads stores only through this package.
"""

from .spec import BuildSpec
from .store import Dataset, StoreError, open_dataset

__all__ = ["BuildSpec", "Dataset", "StoreError", "open_dataset"]
