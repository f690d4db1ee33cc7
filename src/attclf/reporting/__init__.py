"""The report layer behind :mod:`attclf.report`: run-folder reading (``run``), the paper's
numbers (``paper``), tables and the claims check (``tables``), figures (``figures``) and the HTML
page (``html``). Import the public API from :mod:`attclf.report`."""
