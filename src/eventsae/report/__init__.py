"""The run report: a self-contained HTML page plus CSV/Markdown tables and PNG/SVG figures.

    from eventsae.report import build_report
    index = build_report("runs/demo")        # -> runs/demo/report/index.html

See :mod:`eventsae.report.build` for the layout of ``<run>/report/``,
:mod:`eventsae.report.tables` and :mod:`eventsae.report.figures` for what it shows.
"""

from eventsae.config import ReportConfig
from eventsae.report.build import build_report, report_dir

__all__ = ["ReportConfig", "build_report", "report_dir"]
