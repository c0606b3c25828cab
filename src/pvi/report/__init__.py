"""Report: numbers read back from MLflow (``results``), the paper's tables with its published numbers
beside ours (``paper``, ``paper_numbers.json``; plain tables ``tables``), the paper's claims checked
(``claims``), figures and dvc-plots data (``figures``) and reports/REPORT.md (``document``)."""
