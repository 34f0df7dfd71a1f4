"""Reports of run folders: the paper's figures and a self-contained HTML page.

:func:`write_report` is the entry point (``piezoctl report`` and the end of
``simulate``/``compare``).  Reading is :mod:`~piezoctl.report.loaders`,
plotting :mod:`~piezoctl.report.figures_tracking` and
:mod:`~piezoctl.report.figures_model` (functions taking data objects and
returning matplotlib Figures on an Agg canvas), the page
:mod:`~piezoctl.report.html`, and the choice of figures
:mod:`~piezoctl.report.build`.
"""

from piezoctl.report.build import FORMATS, plan_figures, write_report
from piezoctl.report.loaders import RunFolder, load_run_folder

__all__ = ["FORMATS", "RunFolder", "load_run_folder", "plan_figures", "write_report"]
