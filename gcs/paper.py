"""The paper's whole evaluation: every experiment x variant x controller, its tables and figures.

`run_paper` flies each experiment of `paper_experiments()` (every variant, every controller in
`CONTROLLERS`), turns each flight into the paper's indexes with `experiments.evaluate`, and writes
to the output directory:

    results.json   case -> variant -> controller -> metric -> value (NaN as null), plus "meta"
    tables.md      Tables 2, 3 and 4, each cell "ours (paper)", with ordering notes under each
    fig*.png       figures in the spirit of the paper's Figs. 6-23, plus MASMC's adaptive gains

Figures of a case are drawn as soon as its flights are done and its records are then dropped;
only MASMC's gain traces are kept for the last figure.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spider_link.contract import MAV_CMD_USER_1

from .experiments import CONTROLLERS, Experiment, evaluate, paper_experiments
from .inprocess import FlightRecord, fly_experiment

LABELS = {"masmc": "MASMC", "smc": "SMC", "pid": "PID"}
COLORS = {"masmc": "tab:blue", "smc": "tab:orange", "pid": "tab:green"}
# The order the paper's text argues for on every index (lower is better everywhere).
CLAIMED_ORDER = ("masmc", "smc", "pid")
KA_AXES = ("X", "Y", "Z", "ROLL", "PITCH", "YAW")
SIG_DIGITS = 4

FIGURE_FILES = (
    "fig06_altitude_step.png", "fig07_altitude_control.png", "fig08_rangeability.png",
    "fig09_rangeability_control.png", "fig10_12_xy_paths.png", "fig13_18_attitude.png",
    "fig19_perturbed_step.png", "fig20_22_perturbed_xy.png", "fig23_disturbance.png",
    "fig_masmc_gains.png",
)


# ---------------------------------------------------------------------------------------- tables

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


# --------------------------------------------------------------------------------------- figures

def _figure(nrows: int, ncols: int, size: tuple[float, float], sharex: bool | str = False):
    from matplotlib.figure import Figure  # Agg canvas, no pyplot global state

    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig, out_dir: Path, name: str, written: list[Path]) -> None:
    path = out_dir / name
    fig.savefig(path, dpi=110)
    written.append(path)


def _win(rec: FlightRecord, t0: float, t1: float) -> np.ndarray:
    return (rec.t_s >= t0 - 1e-9) & (rec.t_s <= t1 + 1e-9)


def _first(recs: dict[str, FlightRecord]) -> FlightRecord:
    return recs.get("masmc") or next(iter(recs.values()))


def _plot_altitude(ax, recs: dict[str, FlightRecord], t0: float, t1: float, title: str) -> None:
    for c, rec in recs.items():
        w = _win(rec, t0, t1)
        ax.plot(rec.t_s[w], -rec.state[w, 2], color=COLORS.get(c), lw=1.2, label=LABELS.get(c, c))
    ref = _first(recs)
    w = _win(ref, t0, t1)
    ax.plot(ref.t_s[w], ref.reference[w, 2], "k--", lw=1.0, label="reference")
    ax.set_ylabel("altitude [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)


def _plot_u1(ax, recs: dict[str, FlightRecord], t0: float, t1: float, title: str) -> None:
    for c, rec in recs.items():
        w = _win(rec, t0, t1)
        ax.plot(rec.t_s[w], rec.u[w, 0], color=COLORS.get(c), lw=1.0, label=LABELS.get(c, c))
    ax.set_ylabel("u1 (total thrust) [N]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def _fig_altitude_pair(exp: Experiment, flights: dict, out_dir: Path, names: tuple[str, str],
                       what: str, written: list[Path], t_range: tuple[float, float] | None = None) -> None:
    """Altitude responses (names[0]) and u1 (names[1]), one column per variant."""
    t0, t1 = t_range or exp.metrics["window_s"]
    variants = list(flights)
    for name, plot, ylabel in ((names[0], _plot_altitude, "response"), (names[1], _plot_u1, "control signal")):
        fig, axes = _figure(1, len(variants), (6.4 * len(variants), 4.0))
        for ax, v in zip(axes[0], variants):
            plot(ax, flights[v], t0, t1, f"{what}: {ylabel}" + (f" ({v})" if len(variants) > 1 else ""))
            ax.set_xlabel("t [s] after mission start")
        _save(fig, out_dir, name, written)


def _fig_xy(exp: Experiment, flights: dict, out_dir: Path, name: str, what: str, written: list[Path]) -> None:
    """XY path per controller (columns) and variant (rows) against the reference square."""
    t0, t1 = exp.metrics["window_s"]
    variants = list(flights)
    fig, axes = _figure(len(variants), len(CONTROLLERS), (4.2 * len(CONTROLLERS), 4.0 * len(variants)))
    for i, v in enumerate(variants):
        for j, c in enumerate(CONTROLLERS):
            ax = axes[i][j]
            rec = flights[v].get(c)
            if rec is None:
                ax.set_axis_off()
                continue
            w = _win(rec, t0, t1)
            ax.plot(rec.reference[w, 0], rec.reference[w, 1], "k--", lw=1.0, label="reference")
            ax.plot(rec.state[w, 0], rec.state[w, 1], color=COLORS.get(c), lw=1.2, label=LABELS.get(c, c))
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("X (north) [m]")
            ax.set_ylabel("Y (east) [m]")
            ax.set_title(f"{what}: {LABELS.get(c, c)} ({v})")
            ax.grid(alpha=0.3)
            ax.legend(loc="center", fontsize=8)
    _save(fig, out_dir, name, written)


def _fig_attitude(exp: Experiment, rec: FlightRecord, variant: str, out_dir: Path, written: list[Path]) -> None:
    """MASMC on the square: roll/pitch/yaw with references (left), u2/u3/u4 (right); Figs. 13-18."""
    t0, t1 = exp.metrics["window_s"]
    w = _win(rec, t0, t1)
    t = rec.t_s[w]
    deg = 180.0 / math.pi
    refs = (rec.att_ref[w, 0], rec.att_ref[w, 1], rec.reference[w, 3])
    fig, axes = _figure(3, 2, (12.0, 8.5), sharex=True)
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        ax = axes[i][0]
        ax.plot(t, rec.state[w, 6 + i] * deg, color="tab:blue", lw=1.0, label=f"{axis}")
        ax.plot(t, refs[i] * deg, "k--", lw=0.9, label=f"{axis} reference")
        ax.set_ylabel(f"{axis} [deg]")
        ax.set_title(f"MASMC {axis} response, square ({variant})")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[i][1]
        ax.plot(t, rec.u[w, 1 + i], color="tab:red", lw=0.9)
        ax.set_ylabel(f"u{2 + i} [N m]")
        ax.set_title(f"MASMC {axis} control signal u{2 + i}")
        ax.grid(alpha=0.3)
    axes[2][0].set_xlabel("t [s] after mission start")
    axes[2][1].set_xlabel("t [s] after mission start")
    _save(fig, out_dir, "fig13_18_attitude.png", written)


def _disturbance_interval(exp: Experiment) -> tuple[float, float]:
    t_d = float(exp.metrics.get("t_disturbance_s", math.nan))
    dur = next((it.param4 for it in exp.mission if it.command == MAV_CMD_USER_1), 0.0)
    return t_d, t_d + float(dur)


def _fig_disturbance(exp: Experiment, flights: dict, out_dir: Path, written: list[Path]) -> None:
    t0, t1 = exp.metrics["window_s"]
    recs = next(iter(flights.values()))
    fig, axes = _figure(2, 1, (8.0, 6.5), sharex=True)
    _plot_altitude(axes[0][0], recs, t0, t1, "Disturbance rejection: 0.3 N downward at 1.5 m")
    _plot_u1(axes[1][0], recs, t0, t1, "Disturbance rejection: control signal")
    d0, d1 = _disturbance_interval(exp)
    if math.isfinite(d0):
        for ax in (axes[0][0], axes[1][0]):
            ax.axvspan(d0, d1, color="grey", alpha=0.2, lw=0)
        axes[0][0].text(d0, axes[0][0].get_ylim()[1], " force on", va="top", fontsize=8)
    axes[1][0].set_xlabel("t [s] after mission start")
    _save(fig, out_dir, "fig23_disturbance.png", written)


def _fig_gains(gains: dict[str, tuple[str, np.ndarray, np.ndarray, tuple[float, float]]], out_dir: Path,
               written: list[Path]) -> None:
    """MASMC's adaptive switching gain K_a of Z, ROLL, PITCH, YAW: altitude step and square."""
    axes_idx = [KA_AXES.index(a) for a in ("Z", "ROLL", "PITCH", "YAW")]
    cols = list(gains)
    fig, axes = _figure(len(axes_idx), max(1, len(cols)), (6.4 * max(1, len(cols)), 8.5), sharex="col")
    for j, case in enumerate(cols):
        variant, t, ka, (t0, t1) = gains[case]
        w = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
        for i, k in enumerate(axes_idx):
            ax = axes[i][j]
            ax.plot(t[w], ka[w, k], color="tab:purple", lw=1.0)
            ax.set_ylabel(f"K_a {KA_AXES[k]}")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"MASMC adaptive switching gain, {case} ({variant})")
        axes[-1][j].set_xlabel("t [s] after mission start")
    _save(fig, out_dir, "fig_masmc_gains.png", written)


def _case_figures(exp: Experiment, flights: dict, out_dir: Path, written: list[Path]) -> None:
    name = exp.name
    if name == "altitude_step":
        _fig_altitude_pair(exp, flights, out_dir, ("fig06_altitude_step.png", "fig07_altitude_control.png"),
                           "Altitude step 0 -> 1.5 m", written)
    elif name == "rangeability":
        _fig_altitude_pair(exp, flights, out_dir, ("fig08_rangeability.png", "fig09_rangeability_control.png"),
                           "Rangeability 1.2 m / 1.7 m", written)
    elif name == "square":
        _fig_xy(exp, flights, out_dir, "fig10_12_xy_paths.png", "Square", written)
        variant = next(iter(flights))
        if "masmc" in flights[variant]:
            _fig_attitude(exp, flights[variant]["masmc"], variant, out_dir, written)
    elif name == "perturbed_step":
        variant = next(iter(flights))
        fig, axes = _figure(2, 1, (8.0, 6.5), sharex=True)
        t0, t1 = exp.metrics["window_s"]
        _plot_altitude(axes[0][0], flights[variant], t0, t1, "Altitude step at +30 % process perturbation")
        _plot_u1(axes[1][0], flights[variant], t0, t1, "Control signal at +30 % process perturbation")
        axes[1][0].set_xlabel("t [s] after mission start")
        _save(fig, out_dir, "fig19_perturbed_step.png", written)
    elif name == "perturbed_square":
        _fig_xy(exp, flights, out_dir, "fig20_22_perturbed_xy.png", "+30 % perturbation", written)
    elif name == "disturbance":
        _fig_disturbance(exp, flights, out_dir, written)


# ------------------------------------------------------------------------------------------- run

def _json_clean(obj):
    """NaN/inf -> None, numpy scalars -> float, recursively (so json.dumps(allow_nan=False) works)."""
    if isinstance(obj, dict):
        return {str(k): _json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _rel_diff(a, b) -> float | None:
    """|a - b| / max(|b|, 1e-9); None when either is missing or not finite (e.g. never settled)."""
    if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)):
        return None
    return abs(a - b) / max(abs(b), 1e-9)


def run_paper(out_dir: Path, in_process: bool = True, progress: bool = True, instance: int | None = None,
              cases: list[str] | None = None, jobs: int | None = None, state_decimation: int = 5) -> dict:
    """Fly every paper experiment x variant x controller, write results.json, tables.md and figures.

    in_process=False flies each through the real lockstep stack (gcs.stack_runner), `jobs` stacks at
    a time (default: one per core), evaluates it from its capture (out_dir/captures), and also runs
    the in-process runner to report the largest relative difference between the two
    (meta.stack_vs_inprocess). The captures hold sitl/state every `state_decimation`-th physics step
    (default 5: at the control steps, which is what the evaluation reads).

    Returns {"results": case -> variant -> controller -> metric -> value, "meta": wall times and
    flight facts, "tables_md": the tables as markdown, "files": the paths written}.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    experiments = [e for e in paper_experiments() if cases is None or e.name in cases]
    if not experiments:
        raise ValueError(f"no paper case among {cases}")
    n_flights = sum(len(exp.variants) * len(CONTROLLERS) for exp in experiments)

    results: dict = {}
    inprocess_results: dict = {}
    captures: dict = {}
    worst = [0.0, None, None, None]
    if not in_process:
        from .launcher import free_instance
        from .stack_runner import fly_experiments_stack
        instance = free_instance() if instance is None else instance
        jobs = max(1, os.cpu_count() or 1) if jobs is None else int(jobs)
        if jobs < 1:
            raise ValueError(f"--jobs {jobs}: at least 1 flight at a time")
        if state_decimation < 1:
            raise ValueError(f"--state-decimation {state_decimation}: must be >= 1")
    flights_meta: dict = {}
    written: list[Path] = []
    gains: dict = {}
    flown: dict = {}
    walls = {"flights": 0.0, "figures": 0.0}

    def finish_case(exp: Experiment, bar) -> None:
        """Evaluate the case's flights (flying them here when in process), write its figures."""
        records: dict[str, dict[str, FlightRecord]] = {}
        for variant in exp.variants:
            for controller in CONTROLLERS:
                if in_process:
                    bar.set_postfix_str(f"{exp.name}/{variant}/{controller}")
                    t0 = time.perf_counter()
                    rec = fly_experiment(exp, controller, variant)
                    wall = time.perf_counter() - t0
                    walls["flights"] += wall
                    bar.update(1)
                else:
                    rec, capture_path, report, wall, ref = flown.pop((exp.name, variant, controller))
                    captures[capture_path] = report
                ours = evaluate(exp.metrics, rec.samples())
                results.setdefault(exp.name, {}).setdefault(variant, {})[controller] = ours
                if not in_process:
                    inprocess_results.setdefault(exp.name, {}).setdefault(variant, {})[controller] = ref
                    for k, v in ours.items():
                        d = _rel_diff(v, ref.get(k))
                        if d is not None and d > worst[0]:
                            worst[:] = [d, f"{exp.name}/{variant}/{controller}/{k}", v, ref.get(k)]
                sim_s = float(rec.t_s[-1] - rec.t_s[0] + (rec.t_s[1] - rec.t_s[0])) if rec.t_s.size > 1 else 0.0
                flights_meta.setdefault(exp.name, {}).setdefault(variant, {})[controller] = {
                    "wall_s": wall, "sim_s": sim_s, "real_time_factor": sim_s / wall if wall > 0 else None,
                    "completed": bool(rec.completed), "samples": int(rec.t_s.size)}
                records.setdefault(variant, {})[controller] = rec
        t0 = time.perf_counter()
        _case_figures(exp, records, out_dir, written)
        if exp.name in ("altitude_step", "square"):
            variant = next(iter(records))
            if "masmc" in records[variant]:
                rec = records[variant]["masmc"]
                gains[exp.name] = (variant, rec.t_s, rec.k_a, tuple(exp.metrics["window_s"]))
        walls["figures"] += time.perf_counter() - t0

    with tqdm(total=n_flights, desc="paper", unit="flight", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        if in_process:
            for exp in experiments:
                finish_case(exp, bar)
        else:
            # `jobs` stack flights at a time; each case is evaluated and drawn (from its captures) as
            # soon as its last flight is in, while the stacks fly the others
            tasks = [(exp, controller, variant) for exp in experiments for variant in exp.variants
                     for controller in CONTROLLERS]
            left = {exp.name: len(exp.variants) * len(CONTROLLERS) for exp in experiments}
            t0 = time.perf_counter()
            for k, result in fly_experiments_stack(tasks, out_dir / "captures", jobs, instance, state_decimation):
                exp, controller, variant = tasks[k]
                reference = evaluate(exp.metrics, fly_experiment(exp, controller, variant).samples())
                flown[(exp.name, variant, controller)] = (*result, reference)
                bar.set_postfix_str(f"{exp.name}/{variant}/{controller}")
                bar.update(1)
                left[exp.name] -= 1
                if left[exp.name] == 0:
                    finish_case(exp, bar)
            walls["flights"] = time.perf_counter() - t0
    # in case order, whatever order the flights finished in
    order = [exp.name for exp in experiments]
    for d in (results, inprocess_results, flights_meta):
        items = {name: d[name] for name in order if name in d}
        d.clear()
        d.update(items)
    flight_wall, figure_wall = walls["flights"], walls["figures"]

    t0 = time.perf_counter()
    _fig_gains(gains, out_dir, written)
    figure_wall += time.perf_counter() - t0

    tables_md = render_tables(results)
    (out_dir / "tables.md").write_text(tables_md)
    written.append(out_dir / "tables.md")
    meta = {"in_process": in_process, "flights": n_flights, "controllers": list(CONTROLLERS),
            "jobs": 1 if in_process else jobs, "state_decimation": None if in_process else state_decimation,
            "wall_s": {"total": time.perf_counter() - t_start, "flights": flight_wall, "figures": figure_wall},
            "flight": flights_meta}
    if not in_process:
        meta["stack_vs_inprocess"] = {"largest_relative_difference": worst[0], "where": worst[1],
                                      "stack": worst[2], "in_process": worst[3], "tolerance": 1e-3}
        meta["captures"] = {p: {"complete": r["complete"], "samples": r["samples"], "lost": r["lost"]}
                            for p, r in captures.items() if r}
        (out_dir / "results_inprocess.json").write_text(
            json.dumps(_json_clean(inprocess_results), indent=2, allow_nan=False) + "\n")
    (out_dir / "results.json").write_text(
        json.dumps(_json_clean({"meta": meta, **results}), indent=2, allow_nan=False) + "\n")
    written.append(out_dir / "results.json")
    return {"results": results, "meta": meta, "tables_md": tables_md, "files": [str(p) for p in written]}
