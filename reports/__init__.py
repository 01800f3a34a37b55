"""Reports rendered from stored run records only (docs/REPORTS.md).

The unit certificate and the batch report (HTML and PDF), JUnit XML, the MES JSON, measurement
CSV and coefficient exports, all read from the run directories and the SQLite results store
(read-only). Entry points: :mod:`reports.generate` (``render_run``, ``render_batch`` and the
station's ``render_after_run`` / ``render_after_batch``) and ``irhs report``. Never imports
``sequences`` or the drivers: nothing here touches hardware or a running station's state.
"""
