"""The paper's Tables 2-4 beside ours: which metric of which case each row is, the paper's values,
the orderings, and their markdown."""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..experiments import CONTROLLER_LABELS as LABELS

# The order the paper's text argues for on every index (lower is better everywhere).
CLAIMED_ORDER = ("masmc", "smc", "pid")
SIG_DIGITS = 4


@dataclass(frozen=True)
class Row:
    """One index of a paper table: our metric `metric` of `case` (one row per variant) vs the paper."""

    label: str
    case: str
    metric: str
    paper: tuple[float, float, float]  # MASMC, SMC, PID


@dataclass(frozen=True)
class Table:
    title: str
    note: str
    rows: tuple[Row, ...]


_P2_MO = (0, 3.53, 6)
_P2_TS = (3.43, 3.65, 7.62)
TABLES = (
    Table(
        "Table 2. Performance indexes of altitude control",
        "1.5 m step: `altitude_step` (indexes over 0-20 s); rangeability: `rangeability` "
        "(0 -> 1.2 m at 0 s, -> 1.7 m at 10 s; the 1.7 m step's %MO and settling are relative to its "
        "0.5 m size; ISE/IAE/ITAE over the whole 0-20 s). The paper does not state its settling band: "
        "its value is shown beside both the 2 % and the 5 % rows.",
        (
            Row("%MO [%], 1.5 m step", "altitude_step", "overshoot_pct", _P2_MO),
            Row("%MO [%], rangeability 1.2 m", "rangeability", "overshoot_pct_1.2m", (2.08, 10.83, 4.08)),
            Row("%MO [%], rangeability 1.7 m", "rangeability", "overshoot_pct_1.7m", (0, 1.29, 4.64)),
            Row("Settling 2 % [s], 1.5 m step", "altitude_step", "settling_2pct_s", _P2_TS),
            Row("Settling 5 % [s], 1.5 m step", "altitude_step", "settling_5pct_s", _P2_TS),
            Row("Settling 2 % [s], rangeability 1.2 m", "rangeability", "settling_2pct_s_1.2m", (2.91, 2.98, 7.16)),
            Row("Settling 5 % [s], rangeability 1.2 m", "rangeability", "settling_5pct_s_1.2m", (2.91, 2.98, 7.16)),
            Row("Settling 2 % [s], rangeability 1.7 m", "rangeability", "settling_2pct_s_1.7m", (5.35, 3.09, 6.70)),
            Row("Settling 5 % [s], rangeability 1.7 m", "rangeability", "settling_5pct_s_1.7m", (5.35, 3.09, 6.70)),
            Row("ISE [m² s], 1.5 m step", "altitude_step", "ISE", (1.041, 1.048, 1.086)),
            Row("ISE [m² s], rangeability", "rangeability", "ISE", (0.7331, 0.8435, 0.9671)),
            Row("IAE [m s], 1.5 m step", "altitude_step", "IAE", (1.126, 1.130, 1.435)),
            Row("IAE [m s], rangeability", "rangeability", "IAE", (1.309, 1.696, 1.846)),
            Row("ITAE [m s²], 1.5 m step", "altitude_step", "ITAE", (2.611, 2.942, 3.623)),
            Row("ITAE [m s²], rangeability", "rangeability", "ITAE", (6.872, 7.945, 8.423)),
        ),
    ),
    Table(
        "Table 3. Performance indexes of trajectory control",
        "`square`: horizontal error norm over 0-125 s, one row per x-y gain set.",
        (
            Row("ISE [m² s]", "square", "ISE", (4.091, 4.626, 4.72)),
            Row("IAE [m s]", "square", "IAE", (17.14, 17.97, 17.85)),
            Row("ITAE [m s²]", "square", "ITAE", (1032, 1121, 1049)),
        ),
    ),
    Table(
        "Table 4. Performance indexes of robustness validation",
        "%MO perturbation: `perturbed_step` overshoot (thrust and torque coefficients 1.3x); "
        "%MO disturbance: `disturbance` peak |h - 1.5 m| / 1.5 m over 11-21 s (0.3 N down for 1 s at 13 s); "
        "ISE/IAE/ITAE: `perturbed_square`, one row per x-y gain set.",
        (
            Row("%MO perturbation [%]", "perturbed_step", "overshoot_pct", (5.33, 12.4, 8.53)),
            Row("%MO disturbance [%]", "disturbance", "overshoot_pct", (8.8, 19.53, 22.2)),
            Row("ISE [m² s]", "perturbed_square", "ISE", (4.231, 4.985, 4.723)),
            Row("IAE [m s]", "perturbed_square", "IAE", (16.64, 17.67, 17.81)),
            Row("ITAE [m s²]", "perturbed_square", "ITAE", (1051, 1144, 1094)),
        ),
    ),
)


def _round_sig(v: float, digits: int = SIG_DIGITS) -> float:
    """v to `digits` significant digits (what the table shows, so the ranking matches the reader's)."""
    if not math.isfinite(v) or v == 0.0:
        return v
    return float(f"{v:.{digits}g}")


def _fmt(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{_round_sig(v):g}"


def ranking(values: dict[str, float | None]) -> list[list[str]]:
    """Controllers best (lowest) first, grouped where equal; missing/NaN ranks last."""
    key = {c: (math.inf if v is None or not math.isfinite(v) else v) for c, v in values.items()}
    groups: list[list[str]] = []
    for c in sorted(key, key=lambda c: (key[c], CLAIMED_ORDER.index(c) if c in CLAIMED_ORDER else 99)):
        if groups and key[groups[-1][0]] == key[c]:
            groups[-1].append(c)
        else:
            groups.append([c])
    return groups


def ranking_str(groups: list[list[str]]) -> str:
    return " < ".join(" = ".join(LABELS.get(c, c) for c in g) for g in groups)


def paper_inconsistencies(row: Row) -> list[str]:
    """Where the paper's own numbers for `row` break the MASMC < SMC < PID order its text argues."""
    vals = dict(zip(CLAIMED_ORDER, row.paper))
    out = []
    for i, better in enumerate(CLAIMED_ORDER):
        for worse in CLAIMED_ORDER[i + 1:]:
            a, b = vals[better], vals[worse]
            if b < a:
                out.append(f"{LABELS[worse]} beats {LABELS[better]} ({b:g} < {a:g})")
            elif b == a:
                out.append(f"{LABELS[worse]} ties {LABELS[better]} ({a:g})")
    return out


def _variant_rows(table: Table, results: dict) -> list[tuple[Row, str]]:
    return [(row, variant) for row in table.rows for variant in results.get(row.case, {})]


def _ours(results: dict, row: Row, variant: str) -> dict[str, float | None]:
    by_ctrl = results.get(row.case, {}).get(variant, {})
    return {c: _round_sig(v) if (v := by_ctrl.get(c, {}).get(row.metric)) is not None else None
            for c in CLAIMED_ORDER}


def render_table(table: Table, results: dict) -> str:
    lines = [f"## {table.title}", "", table.note, "",
             "Each cell: ours (paper). Lower is better on every index. n/a: not reached / not settled "
             "inside the window.", "",
             "| Index | Flight | " + " | ".join(LABELS[c] for c in CLAIMED_ORDER) + " |",
             "|---|---|" + "---:|" * len(CLAIMED_ORDER)]
    vrows = _variant_rows(table, results)
    for row, variant in vrows:
        ours = _ours(results, row, variant)
        cells = [f"{_fmt(ours[c])} ({p:g})" for c, p in zip(CLAIMED_ORDER, row.paper)]
        lines.append(f"| {row.label} | {row.case} / {variant} | " + " | ".join(cells) + " |")
    lines.append("")

    lines.append("Paper's own ordering (its text argues MASMC < SMC < PID on every index):")
    bad = [(row, inc) for row in table.rows if (inc := paper_inconsistencies(row))]
    if bad:
        lines += [f"- {row.label}: paper ranks {ranking_str(ranking(dict(zip(CLAIMED_ORDER, row.paper))))}"
                  f" — {'; '.join(inc)}" for row, inc in bad]
    else:
        lines.append("- consistent on every row of this table.")
    lines.append("")

    lines.append("Our ordering vs the paper's:")
    differ = []
    for row, variant in vrows:
        ours = ranking(_ours(results, row, variant))
        paper = ranking(dict(zip(CLAIMED_ORDER, row.paper)))
        if ours != paper:
            differ.append(f"- {row.label} [{row.case} / {variant}]: ours {ranking_str(ours)}, "
                          f"paper {ranking_str(paper)}")
    lines.append(f"- same ordering on {len(vrows) - len(differ)} of {len(vrows)} rows"
                 + (":" if not differ else "; differs on:"))
    lines += differ
    claimed = sum(ranking(_ours(results, r, v)) == [[c] for c in CLAIMED_ORDER] for r, v in vrows)
    lines.append(f"- ours follows MASMC < SMC < PID strictly on {claimed} of {len(vrows)} rows.")
    lines.append("")
    return "\n".join(lines)


def render_tables(results: dict) -> str:
    head = ["# Paper comparison: Rolling Spider MASMC / SMC / PID", "",
            f"Values rounded to {SIG_DIGITS} significant digits; orderings are computed from the rounded "
            "values as shown.", ""]
    return "\n".join(head + [render_table(t, results) for t in TABLES])
