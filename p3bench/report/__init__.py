"""Reports: the paper's Tables 1 and 2 and Figs. 1, 4, 5 and 6 regenerated from stored run results.

:func:`p3bench.report.results.collect_results` reads the runs, :func:`p3bench.report.build.write_report`
writes every table (Markdown, CSV, LaTeX) and figure (PNG), deterministically.
"""
