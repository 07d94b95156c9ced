"""ibr: photos to a fly-through video through a cached DAG of stages."""

__version__ = "0.1.0"
