"""ibr: photos to a fly-through video through a cached DAG of stages."""

import os

__version__ = "0.1.0"

# numba's parallel kernels: OpenMP first. The default order tries TBB first and warns where
# the installed TBB is too old. Set before numba is imported (it reads the variable once).
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")
