"""The benchmark report: the paper's tables and figures, robust statistics, index.md / index.html.

Compute (pure pandas): :mod:`.common` (row selection, median-seed protocol), :mod:`.tables`
(Tables 2-5), :mod:`.aggregates` (IQM, worst case, probability of improvement).
Plot (matplotlib, Agg): :mod:`.style`, :mod:`.figures` (Figures 3-8).
Assemble: :mod:`.render` (Markdown / HTML / LaTeX), :mod:`.sources` (provenance), :mod:`.build`.

``build_report`` is imported lazily so that importing this package does not load matplotlib.
"""

__all__ = ["build_report"]


def __getattr__(name):
    if name == "build_report":
        from asabench.report.build import build_report

        return build_report
    raise AttributeError(f"module 'asabench.report' has no attribute {name!r}")
