"""`run_paper`: fly every paper experiment x variant x controller, evaluate, write results, tables, figures."""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..experiments import CONTROLLERS, Experiment, evaluate, paper_experiments
from ..inprocess import FlightRecord, fly_experiment
from .figures import case_figures, gains_figure, masmc_gains
from .tables import render_tables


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
        from ..launcher import free_instance
        from ..stack_runner import fly_experiments_stack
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
        case_figures(exp, records, out_dir, written)
        kept = masmc_gains(exp, records)
        if kept is not None:
            gains[exp.name] = kept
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
    gains_figure(gains, out_dir, written)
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
