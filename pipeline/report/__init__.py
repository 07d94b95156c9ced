"""Reports to look at results: out/report.html for a workdir, out/compare.html for several
methods (html.py), from the artifacts a run used (data.py), with SVG figures (svg.py)."""

from .html import write_compare, write_report

__all__ = ["write_compare", "write_report"]
