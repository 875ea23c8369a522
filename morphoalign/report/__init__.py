"""Off-screen reports of a finished run: figures (PNG), tables (CSV) and index.html.

The main entry point is :func:`build_report`; rendering meshes needs an
off-screen OpenGL path (EGL or OSMesa), which is probed in a child process
first, and every other figure is drawn with matplotlib's Agg backend.
"""

from morphoalign.report.build import Figure, FigureProblem, ReportSummary, build_report

__all__ = ["Figure", "FigureProblem", "ReportSummary", "build_report"]
