"""The paper's published values beside a sweep's own (``vs_paper.md``; docs/method.md §6–7).

``PUBLISHED`` holds the EnduRL paper's values this project has: cells of its main table (ring
at 85 veh/km, bottleneck at 3600 veh/h) and of its Table I (ring at 81 veh/km). A value is
given the way the paper gives it: absolute, as a multiple of IDM's, as a change against IDM's,
or as a range over several cells. A cell that is not listed is not known here, never zero:
adding its value to ``PUBLISHED`` puts it in every report.

:func:`vs_paper_markdown` lists every cell of the sweep's main table (paper basis, then the
network-wide value of TTC / DRAC, whose basis the paper's classic bottleneck cells have), its
direction against IDM's at the same penetration, and the paper's value and direction where known;
then Table I beside the paper's rows.
"""
from __future__ import annotations

import math
from typing import Literal, NamedTuple

import pandas as pd

Form = Literal["absolute", "times_idm", "change_vs_idm", "range"]

# metric → True when higher is better (docs/method.md §6)
HIGHER_IS_BETTER = {"ttc_worst_s": True, "drac_worst": False, "fuel_mpg": True, "throughput_veh_per_h": True,
                    "cav": False, "war": True}
NETWORK_WIDE = {"ttc_worst_s": "ttc_worst_all_s", "drac_worst": "drac_worst_all"}
PAPER_RING_DENSITIES = (84.0, 86.0)  # the paper's 85 veh/km; the 260 m ring is 84.6
PAPER_INFLOW_VEH_PER_H = 3600.0


class PublishedCell(NamedTuple):
    """One value of the paper's main table; ``penetration`` None: every penetration (IDM)."""
    env: Literal["ring", "bottleneck"]
    row: str  # main-table row key (endurl/experiments/reports/tables.py ROW_NAMES)
    penetration: float | None
    metric: str
    value: float | tuple[float, float]
    form: Form = "absolute"
    note: str = ""


class PublishedStabilisation(NamedTuple):
    """One row of the paper's Table I (ring 81 veh/km)."""
    controller: str
    platoon: float | None
    min_rvs: int
    time_s: str
    speed_mps: str


HV_BASIS = "the paper's classic bottleneck safety cells are over the human inflow: compare the network-wide value"
PUBLISHED: tuple[PublishedCell, ...] = (
    PublishedCell("ring", "endurl", 0.05, "ttc_worst_s", 5.07),
    PublishedCell("ring", "endurl", 0.05, "war", 0.91),
    PublishedCell("ring", "endurl", 0.05, "cav", 0.02),
    PublishedCell("ring", "endurl", 0.2, "ttc_worst_s", 5.38),
    PublishedCell("ring", "endurl", 0.4, "ttc_worst_s", 4.59),
    PublishedCell("ring", "endurl", 0.6, "ttc_worst_s", 4.42),
    PublishedCell("ring", "endurl", 0.05, "throughput_veh_per_h", 1.29, "times_idm"),
    PublishedCell("ring", "endurl", 0.4, "throughput_veh_per_h", 1.47, "times_idm"),
    PublishedCell("ring", "rl", 0.05, "throughput_veh_per_h", 1060.0, note="RL+L"),
    PublishedCell("ring", "bcm", 0.05, "ttc_worst_s", 1.03),
    PublishedCell("ring", "bcm", 0.05, "drac_worst", 2.87),
    PublishedCell("bottleneck", "idm", None, "throughput_veh_per_h", 1652.0, note="no RVs: one value"),
    PublishedCell("bottleneck", "endurl", 0.05, "throughput_veh_per_h", 0.26, "change_vs_idm"),
    PublishedCell("bottleneck", "endurl", 0.4, "throughput_veh_per_h", 0.41, "change_vs_idm"),
    PublishedCell("bottleneck", "endurl", 0.05, "drac_worst", -0.55, "change_vs_idm"),
    PublishedCell("bottleneck", "endurl", 0.2, "drac_worst", -0.66, "change_vs_idm"),
    *(PublishedCell("bottleneck", row, None, metric, span, "range", note=HV_BASIS)
      for row in ("fs", "piws", "bcm", "lacc")
      for metric, span in (("ttc_worst_s", (1.2, 1.5)), ("drac_worst", (4.9, 6.2)))),
)
PUBLISHED_TABLE_I: tuple[PublishedStabilisation, ...] = (
    PublishedStabilisation("lacc", None, 9, "several hundred", "≈ 5.3"),
    PublishedStabilisation("endurl_safety", None, 1, "130", "5.28"),
    PublishedStabilisation("endurl_safety", 0.2, 4, "59", "4.86"),
    PublishedStabilisation("endurl_safety", 0.4, 9, "185", "5.53"),
    PublishedStabilisation("rl_local", None, 1, "74", "5.25"),
)
AMBIGUITIES = (
    ("The paper's EnduRL row takes its safety and stability cells (TTC, DRAC, CAV, WAR) from the "
     "safety+stability RV and its efficiency cells (FE, throughput) from the efficiency RV; so does ours."),
    ("The paper's main-table ring is at 85 veh/km and its Table I ring at 81 veh/km; the 260 m ring "
     "is 84.6 veh/km."),
    ("The paper gives some learned-RV results only relative to IDM (× IDM, % against IDM); with its "
     "IDM cell unknown here, only the direction of such a cell is compared."),
    ("TTC and DRAC are over the RVs whose leader is an HV (IDM: all vehicles). The paper's classic "
     "bottleneck safety cells were computed over the human inflow, so they are network-wide numbers, "
     "and only a range over those cells (TTC 1.2–1.5 s, DRAC 4.9–6.2) is listed."),
    "Table I: the paper gives LACC's time to stabilise as several hundred seconds.",
)


def _env_of(label: str) -> tuple[str, float]:
    """("ring", density) or ("bottleneck", inflow) of a report's environment label."""
    kind, value = label.split()[:2]
    return kind.lower(), float(value)


def is_paper_condition(label: str) -> bool:
    env, level = _env_of(label)
    if env == "ring":
        return PAPER_RING_DENSITIES[0] <= level <= PAPER_RING_DENSITIES[1]
    return level == PAPER_INFLOW_VEH_PER_H


def published_cell(env: str, row: str, penetration: float, metric: str) -> PublishedCell | None:
    for c in PUBLISHED:
        if (c.env, c.row, c.metric) == (env, row, metric) and (c.penetration is None or
                                                              math.isclose(c.penetration, penetration)):
            return c
    return None


def direction(value: float, idm: float, metric: str) -> str:
    """``value`` against IDM's: its change in % and whether that is better or worse (docs/method.md §6)."""
    if not (math.isfinite(value) and math.isfinite(idm)):
        if math.isinf(value) and metric == "ttc_worst_s":
            return "better (∞)" if math.isfinite(idm) else "same (∞)"
        return "—"
    if idm == 0:
        return "same" if value == 0 else ("better" if (value > 0) == HIGHER_IS_BETTER[metric] else "worse")
    change = (value - idm) / abs(idm)
    if abs(change) < 0.005:
        return f"{change:+.0%} (same)"
    return f"{change:+.0%} ({'better' if (change > 0) == HIGHER_IS_BETTER[metric] else 'worse'})"


def paper_text(cell: PublishedCell) -> str:
    if cell.form == "times_idm":
        return f"{cell.value:g} × IDM"
    if cell.form == "change_vs_idm":
        return f"{cell.value:+.0%} vs IDM"
    if cell.form == "range":
        lo, hi = cell.value
        return f"{lo:g}–{hi:g} (range of the classic rows)"
    return f"{cell.value:g}"


def paper_direction(cell: PublishedCell, metric: str) -> str:
    idm = published_cell(cell.env, "idm", 0.0, metric)
    if cell.form == "times_idm":
        return direction(cell.value, 1.0, metric)
    if cell.form == "change_vs_idm":
        return direction(1.0 + cell.value, 1.0, metric)
    if cell.form == "absolute" and idm is not None and idm.form == "absolute" and cell.row != "idm":
        return direction(cell.value, idm.value, metric)
    return "—"


def _mean(values: pd.DataFrame, env: str, key: str, key_col: str, penetration: float, metric: str) -> float:
    sel = values[(values["env"] == env) & (values[key_col] == key) & (values["penetration"] == penetration)
                 & (values["metric"] == metric)]
    if sel.empty:
        return math.nan
    s = sel.iloc[0]
    if s["n_valid"] == 0 and s["n_inf"] == s["n"] and s["n"] > 0:
        return math.inf
    return float(s["mean"])


def _war_direction(long: pd.DataFrame, env: str, penetration: float, ours: pd.Series) -> str:
    """WAR against IDM's, which is Unstable where IDM never stabilises the traffic."""
    sel = long[(long["env"] == env) & (long["row"] == "idm") & (long["penetration"] == penetration)
               & (long["metric"] == "war")]
    if len(sel) and sel.iloc[0]["n_valid"] == 0:
        return "stable (IDM Unstable)" if ours["n_valid"] else "—"
    idm = float(sel.iloc[0]["mean"]) if len(sel) else math.nan
    return direction(float(ours["mean"]), idm, "war")


def main_comparison(long: pd.DataFrame, companion_long: pd.DataFrame, row_names: dict[str, str],
                    metric_names: dict[str, str], cell_text) -> pd.DataFrame:
    """Every cell of the main table (``long``, reports.main_table's long form) beside IDM's and the paper's.

    ``row_names`` / ``metric_names``: the main table's row and column names; ``cell_text(summary_row,
    metric)`` formats one of our cells as the main table does.
    """
    rows = []
    if long.empty:
        return pd.DataFrame()
    order = {r: i for i, r in enumerate(row_names)}
    metrics = list(HIGHER_IS_BETTER)
    long = long[long["metric"].isin(metrics)]
    long = long.assign(_env=[not e.startswith("Ring") for e in long["env"]], _row=long["row"].map(order),
                       _metric=long["metric"].map(metrics.index))
    for _, s in long.sort_values(["_env", "env", "penetration", "_row", "_metric"], kind="stable").iterrows():
        env_label, row, p, metric = s["env"], s["row"], float(s["penetration"]), s["metric"]
        env = _env_of(env_label)[0]
        ours = _mean(long, env_label, row, "row", p, metric)
        idm = _mean(long, env_label, "idm", "row", p, metric)
        wide = NETWORK_WIDE.get(metric)
        wide_text = ""
        if wide and not companion_long.empty:
            sel = companion_long[(companion_long["env"] == env_label) & (companion_long["controller"] == s["controller"])
                                 & (companion_long["penetration"] == p) & (companion_long["metric"] == wide)]
            wide_text = cell_text(sel.iloc[0].to_dict(), metric) if len(sel) else ""
        cell = published_cell(env, row, p, metric) if is_paper_condition(env_label) else None
        rows.append({"Environment": env_label, "Penetration": f"{p * 100:g} %", "Row": row_names.get(row, row),
                     "Metric": metric_names[metric], "Ours": cell_text(s.to_dict(), metric),
                     "Ours vs IDM": "" if row == "idm" else _war_direction(long, env_label, p, s) if metric == "war"
                     else direction(ours, idm, metric),
                     "Ours network-wide": wide_text,
                     "Paper": paper_text(cell) if cell else "—",
                     "Paper vs IDM": paper_direction(cell, metric) if cell and row != "idm" else "—"})
    return pd.DataFrame(rows)


def table_i_comparison(stab: pd.DataFrame, labels: dict[str, str]) -> pd.DataFrame:
    """The sweep's Table I (reports.stabilization_table) with the paper's row beside each of ours."""
    if stab.empty:
        return pd.DataFrame()
    paper = {}
    for r in PUBLISHED_TABLE_I:
        name = labels.get(r.controller, r.controller)
        if r.platoon is not None:
            name = f"{name}, {round(r.platoon * 100):g} % platoon"
        paper[name] = r
    out = stab[["Controller", "Min. RVs", "Time to stabilise (s)", "Avg. speed once stable (m/s)"]].copy()
    out["Paper min. RVs"] = [str(paper[c].min_rvs) if c in paper else "—" for c in out["Controller"]]
    out["Paper time (s)"] = [paper[c].time_s if c in paper else "—" for c in out["Controller"]]
    out["Paper speed (m/s)"] = [paper[c].speed_mps if c in paper else "—" for c in out["Controller"]]
    return out


# why a cell's direction against IDM can differ from the paper's, where it is known:
# (network, the main table's column) → the reason (docs/method.md)
KNOWN_REASONS = {
    ("bottleneck", "FE (mpg)"): "our bottleneck's IDM runs at 10.4 mpg against the paper's 15.8: the paper's road "
                                "has a 23 m/s speed limit and a tighter merge (docs/method.md §8)",
}


def _verdict(text: str) -> str | None:
    for word in ("better", "worse", "same"):
        if word in text:
            return word
    return "better" if text.startswith("stable (IDM Unstable)") else None


def direction_summary(main: pd.DataFrame) -> str:
    """Per network: of the cells whose direction against IDM the paper's values give, how many
    of ours go the same way, and which do not (with the reason where it is known)."""
    if main.empty:
        return ""
    lines = []
    for env in ("ring", "bottleneck"):
        here = main[[e.lower().startswith(env) for e in main["Environment"]]]
        published = here[here["Paper"] != "—"]
        both = [(r, _verdict(r["Ours vs IDM"]), _verdict(r["Paper vs IDM"])) for _, r in published.iterrows()]
        both = [(r, o, q) for r, o, q in both if o is not None and q is not None]
        if published.empty:
            continue
        agree = [r for r, o, q in both if o == q]
        lines.append(f"- **{env.capitalize()}**: {len(agree)} of {len(both)} cells go the paper's way against IDM "
                     f"({len(published)} cells published here, {len(published) - len(both)} of them without a "
                     "direction against IDM in the paper).")
        for r, o, q in both:
            if o != q:
                reason = KNOWN_REASONS.get((env, r["Metric"]))
                lines.append(f"  - {r['Penetration']} {r['Row']} {r['Metric']}: ours {r['Ours vs IDM']}, the paper "
                             f"{r['Paper vs IDM']}" + (f": {reason}" if reason else ""))
    return "## Summary\n\n" + "\n".join(lines) + "\n\n" if lines else ""


def vs_paper_markdown(sweep_name: str, main: pd.DataFrame, table_i: pd.DataFrame, markdown) -> str:
    """``vs_paper.md``: a summary of the directions, the two comparisons and what in the paper is ambiguous."""
    known = int((main["Paper"] != "—").sum()) if len(main) else 0
    parts = [(f"# {sweep_name}: beside the paper\n\n"
              "Every cell of our main table and Table I beside the EnduRL paper's published value where this "
              f"project has it ({known} of {len(main)} main-table cells here; “—”: not known here, never zero; "
              "the values are in endurl/experiments/reports/published.py). “vs IDM”: the change against IDM's "
              "cell at the same penetration, and whether it is better or worse (higher is better for TTC, FE, "
              "throughput and WAR; lower for DRAC and CAV). “Ours network-wide”: TTC / DRAC over all vehicles.\n\n"),
             direction_summary(main), "## Main table\n\n", markdown(main) if len(main) else "_no evaluation runs_\n",
             "\n## Table I (ring 81 veh/km)\n\n", markdown(table_i) if len(table_i) else "_no stabilisation runs_\n",
             "\n## Where the paper is ambiguous\n\n", "".join(f"- {a}\n" for a in AMBIGUITIES)]
    return "".join(parts)
