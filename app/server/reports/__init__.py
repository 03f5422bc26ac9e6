"""Session reports and CSV exports of blind sessions.

:mod:`~app.server.reports.content` gathers one finished session's report from the store
into plain dataclasses (SI units, no formatting); :mod:`~app.server.reports.text` turns
them into the words and numbers people read, once for both renderings;
:mod:`~app.server.reports.html` and :mod:`~app.server.reports.pdf` lay them out, and
:mod:`~app.server.reports.csv` writes the trial table and the results for a spreadsheet.
"""
