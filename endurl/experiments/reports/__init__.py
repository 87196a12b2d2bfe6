"""Reports: a sweep's results as tables and figures in ``results/<sweep>/`` (docs/sweeps.md).

- :mod:`.tables`: the paper's main table, its companion, Table I (cells: mean ± std over seeds);
- :mod:`.published`: the paper's published cells, beside ours (``vs_paper.md``);
- :mod:`.figures`: the report's figures;
- :mod:`.write`: the whole report (:func:`.write.write_report`);
- :mod:`.files`: atomic writes into a results directory.
"""
