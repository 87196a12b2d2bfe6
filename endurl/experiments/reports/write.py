"""The whole report of a sweep in ``results/<sweep>/`` (:func:`write_report`): the tables of
:mod:`.tables`, the comparison with the paper (:mod:`.published`) and the figures of :mod:`.figures`."""
from __future__ import annotations

from pathlib import Path

from endurl.experiments.reports import published
from endurl.experiments.reports.figures import (
    copy_run_figures,
    metric_figures,
    robustness_figures,
    stabilization_figure,
)
from endurl.experiments.reports.files import atomic_write_text
from endurl.experiments.reports.tables import (
    COMPANION_METRICS,
    LABELS,
    ROW_NAMES,
    TABLE_METRICS,
    _with_collisions,
    format_cell,
    frame,
    main_table,
    markdown,
    stabilization_table,
)


def failures_md(records: list[dict]) -> str:
    failed = [r for r in records if r.get("status") == "failed"]
    if not failed:
        return ""
    lines = [f"\n**{len(failed)} failed trial(s)** (not in the table; rerun the sweep to retry them):\n"]
    lines += [f"- `{r['key']}`: {(r.get('error') or '').splitlines()[0] if r.get('error') else 'error'}"
              for r in failed]
    return "\n".join(lines) + "\n"


def write_report(sweep_name: str, records: list[dict], results_dir: Path, trials_dir: Path,
                 figures: bool = True) -> dict:
    """Write every report file; returns ``{"files": [...], "summary": {...}}``."""
    results_dir = Path(results_dir)
    files: list[Path] = []
    ev = [r for r in records if r["stage"] == "evaluate"]
    st = [r for r in records if r["stage"] == "stability"]

    table, long = main_table(frame(ev, "evaluate"))
    head = (f"# {sweep_name}: main table\n\nmean ± std (number of seeds) over the perturbation window "
            f"(docs/method.md §6–7). TTC/DRAC/CAV/WAR: safety+stability RV; FE/throughput: efficiency RV. "
            f"TTC/DRAC over the RVs whose leader is an HV (IDM: all vehicles); Collisions: overlap episodes "
            f"summed over the seeds, and a cell from runs with collisions says so. "
            f"Network-wide and other measures: table_companion.md.\n\n")
    atomic_write_text(results_dir / "table.md", head + markdown(table) + failures_md(ev))
    atomic_write_text(results_dir / "table.csv", table.to_csv(index=False))
    atomic_write_text(results_dir / "table_values.csv", long.to_csv(index=False))
    files += [results_dir / "table.md", results_dir / "table.csv", results_dir / "table_values.csv"]
    companion, companion_long = main_table(frame(ev, "evaluate"), COMPANION_METRICS, merge_rows=False)
    head = (f"# {sweep_name}: beside the main table\n\nEvery controller alone, mean ± std (seeds) over the "
            f"perturbation window (docs/method.md §6): TTC/DRAC over all vehicles (network-wide, the basis of "
            f"the paper's classic bottleneck cells), the worst TTC and smallest gap of RVs behind RVs, time with "
            f"TTC < 4 s per vehicle-hour (TET, over the main table's vehicles), the fleet's fuel economy "
            f"(total miles / total gallons) and the share of RV steps SUMO's safe-speed check overrode.\n\n")
    atomic_write_text(results_dir / "table_companion.md", head + markdown(companion))
    atomic_write_text(results_dir / "table_companion.csv", companion.to_csv(index=False))
    atomic_write_text(results_dir / "table_companion_values.csv", companion_long.to_csv(index=False))
    files += [results_dir / f"table_companion.{ext}" for ext in ("md", "csv")] + \
        [results_dir / "table_companion_values.csv"]

    sdf = frame(st, "stability")
    stab = stabilization_table(sdf)
    head = (f"# {sweep_name}: stabilisation (paper Table I)\n\nRing, RVs take over after the warm-up, "
            f"stable = speed std across vehicles ≤ 0.2 m/s for 100 steps (docs/method.md §6.3). Time: mean ± std "
            f"(seeds) at the minimum stabilising RV count.\n\n")
    atomic_write_text(results_dir / "stabilization.md", head + markdown(stab) + failures_md(st))
    atomic_write_text(results_dir / "stabilization.csv", stab.to_csv(index=False))
    files += [results_dir / "stabilization.md", results_dir / "stabilization.csv"]

    def cell_text(s: dict, metric: str) -> str:
        return _with_collisions(format_cell(s, metric, TABLE_METRICS[metric][1]), s)

    versus = published.main_comparison(long, companion_long, ROW_NAMES,
                                       {m: col for m, (col, _) in TABLE_METRICS.items()}, cell_text)
    atomic_write_text(results_dir / "vs_paper.md", published.vs_paper_markdown(
        sweep_name, versus, published.table_i_comparison(stab, LABELS), markdown))
    files.append(results_dir / "vs_paper.md")

    if figures:
        fig_dir = results_dir / "figures"
        fig_dir.mkdir(parents=True, exist_ok=True)
        files += metric_figures(long, fig_dir)
        files += robustness_figures(frame(ev, "evaluate"), fig_dir)
        files += stabilization_figure(sdf, fig_dir)
        files += copy_run_figures(ev + st, trials_dir, fig_dir / "runs")
    summary = {"evaluate_finished": sum(r["status"] == "finished" for r in ev),
               "evaluate_failed": sum(r["status"] == "failed" for r in ev),
               "stability_finished": sum(r["status"] == "finished" for r in st),
               "stability_failed": sum(r["status"] == "failed" for r in st)}
    return {"files": files, "summary": summary}
