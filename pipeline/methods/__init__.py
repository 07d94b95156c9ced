"""The image-based-rendering methods, one subpackage each.

A method's package holds its proxy stage (`stage.py`), its algorithms and kernels, and
its renderer (`render.py`), and declares itself in `__init__.py` as a module-level
`METHOD = Method(...)` (pipeline.core.stage.Method), which pipeline.core.registry finds.
Adding a method is adding a package here; no other file changes.
"""
