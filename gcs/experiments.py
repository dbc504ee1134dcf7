"""The paper's experiments (`missions/paper/*.json`) and how each is evaluated.

An experiment file names its mission (a .waypoints file beside it), the process perturbation, the
parameter overrides, its variants (e.g. the two x-y gain sets) and the metric windows. Times are
seconds after mission start. `evaluate` is the single place that turns a flight's samples into the
paper's indexes, whether they came from the in-process runner, the MAVLink stream or a capture.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from autopilot.mission_item import MissionItem
from sitl.vehicle_params import Perturbation

from . import metrics
from .mission_files import load_mission

PAPER_DIR = Path(str(resources.files("spider_missions") / "paper"))     # missions/paper, installed or not
CONTROLLERS = ("masmc", "smc", "pid")
CONTROLLER_LABELS = {"masmc": "MASMC", "smc": "SMC", "pid": "PID"}     # as tables and figures name them
CASE_ORDER = ("altitude_step", "rangeability", "square", "perturbed_step", "perturbed_square", "disturbance")


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    mission: list[MissionItem]
    mission_path: Path
    perturbation: Perturbation
    params: dict[str, float]
    variants: dict[str, dict[str, float]]
    metrics: dict
    max_duration_s: float
    path: Path = field(default=Path())


def load_experiment(path: str | Path) -> Experiment:
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
        mission_path = path.parent / raw["mission"]
        return Experiment(
            name=raw["name"], title=raw["title"],
            mission=load_mission(mission_path), mission_path=mission_path,
            perturbation=Perturbation(**raw.get("perturbation", {})),
            params=dict(raw.get("params", {})), variants=dict(raw.get("variants", {"default": {}})),
            metrics=dict(raw["metrics"]), max_duration_s=float(raw["max_duration_s"]), path=path)
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: bad experiment file: {exc}") from exc


def paper_experiments() -> list[Experiment]:
    return [load_experiment(PAPER_DIR / f"{name}.json") for name in CASE_ORDER]


def controller_params(controller: str) -> dict[str, float]:
    """The paper compares the altitude and attitude laws; the x-y loop stays PID in all three."""
    law = {"pid": 0, "smc": 1, "masmc": 2}[controller]
    return {"ALT_CTRL": law, "ATT_CTRL": law}


@dataclass
class Samples:
    """Position and reference samples on a common sim-time base [s after mission start]."""

    t_s: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    alt_m: np.ndarray
    ref_north_m: np.ndarray
    ref_east_m: np.ndarray
    ref_alt_m: np.ndarray


def evaluate(spec: dict, s: Samples) -> dict[str, float]:
    """The paper's indexes for one flight, as the experiment's metric spec defines them."""
    t0, t1 = spec["window_s"]
    kind = spec["kind"]
    out: dict[str, float] = {}
    if kind == "altitude":
        e = s.ref_alt_m - s.alt_m
        out.update(metrics.error_indexes(s.t_s, e, t0, t1))
        for i, step in enumerate(spec["steps"]):
            r = metrics.step_response(s.t_s, s.alt_m, step["t_s"], step["from_m"], step["to_m"], step["until_s"])
            suffix = "" if len(spec["steps"]) == 1 else f"_{step['to_m']:g}m"
            out.update({f"{k}{suffix}": v for k, v in r.items()})
    elif kind == "trajectory":
        e = metrics.horizontal_error(s.north_m, s.east_m, s.ref_north_m, s.ref_east_m)
        out.update(metrics.error_indexes(s.t_s, e, t0, t1))
        out["max_alt_error_m"] = float(np.max(np.abs((s.ref_alt_m - s.alt_m)[(s.t_s >= 5.0) & (s.t_s < t1)])))
    elif kind == "disturbance":
        out["overshoot_pct"] = metrics.peak_deviation_pct(s.t_s, s.alt_m, spec["ref_m"], t0, t1)
        out.update(metrics.error_indexes(s.t_s, s.ref_alt_m - s.alt_m, t0, t1))
    else:
        raise ValueError(f"unknown metric kind {kind!r}")
    return out


def mission_indexes(s: Samples) -> dict[str, dict[str, float]]:
    """What `spider-gcs fly` and `spider-gcs report` print for any mission: ISE, IAE, ITAE of the
    horizontal error norm and of the altitude error, over the whole mission from its start."""
    t_end = float(s.t_s[-1]) + 1.0 if s.t_s.size else 1.0
    return {
        "horizontal": metrics.error_indexes(
            s.t_s, metrics.horizontal_error(s.north_m, s.east_m, s.ref_north_m, s.ref_east_m), 0.0, t_end),
        "altitude": metrics.error_indexes(s.t_s, s.ref_alt_m - s.alt_m, 0.0, t_end),
    }
