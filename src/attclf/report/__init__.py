"""The report of a run folder: Table 1, Table 2, all metrics, the paper's claims checked with
confidence intervals, figures and a self-contained ``report.html``.

Modules: ``run_folder`` (reading a run folder; every artefact optional), ``paper`` (the paper's
methods and numbers), ``tables`` (the table type, number formats, Table 1, Table 2, all
metrics), ``claims`` (the claims check and its multiplicity correction), ``stats`` (hierarchical
bootstrap intervals over training seeds and episodes, verdicts), ``figures``, ``notes`` (the
generated notes), ``html`` and ``writer`` (everything into the folder).
"""

from __future__ import annotations

from attclf.report.claims import ClaimRow, check_claims, claims_table
from attclf.report.run_folder import RunFolder, load_run
from attclf.report.tables import Table, metrics_table, table1, table2
from attclf.report.writer import table1_text, write_report

__all__ = ["ClaimRow", "RunFolder", "Table", "check_claims", "claims_table", "load_run", "metrics_table", "table1",
           "table1_text", "table2", "write_report"]
