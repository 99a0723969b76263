"""The report: Figs. 6-8 (``figures``), its markdown tables (``tables``, ``student_text``),
REPORT.md and metrics.json (``write``), and the picture of one run (``curves``, ``plot``)."""
