"""Controller, mixer and cascade checks through their compiled interfaces."""
import numpy as np
import pytest

from autopilot.control.laws import adapt_gain, switching
from autopilot.mixer import allocation, mix
from autopilot.params import PARAM_SPECS, ParamError, ParamStore
from gcs.experiments import evaluate, load_experiment, PAPER_DIR
from gcs.inprocess import experiment_params, fly

KT, KQ, ARM = 4.7197e-8, 1.1420e-10, 0.0624


def test_param_names_fit_mavlink():
    assert all(len(s.name) <= 16 for s in PARAM_SPECS)
    assert len({s.name for s in PARAM_SPECS}) == len(PARAM_SPECS)


def test_param_store_refuses_bad_values_and_keeps_old():
    p = ParamStore()
    old = p.get("MASMC_Z_K")
    for bad in (float("nan"), float("inf"), -1.0):
        with pytest.raises(ParamError):
            p.set("MASMC_Z_K", bad)
    assert p.get("MASMC_Z_K") == old
    with pytest.raises(ParamError):
        p.set("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ParamError):
        p.set_many({"SMC_Z_KP": 3.0, "ALT_CTRL": 7})
    assert p.get("SMC_Z_KP") == ParamStore().get("SMC_Z_KP")


def test_mixer_inverts_allocation_within_limits():
    u = np.array([0.67, 2e-4, -1.5e-4, 3e-6])
    cmd = mix(u, KT, KQ, ARM, 1.202)
    assert np.all((cmd > 10) & (cmd < 500))
    assert np.allclose(allocation(cmd, KT, KQ, ARM), u, rtol=1e-9, atol=1e-15)


def test_mixer_keeps_roll_pitch_over_thrust_and_yaw():
    # Full thrust plus a roll command: thrust gives way, the roll moment is kept exactly.
    u = np.array([1.202, 6e-3, 0.0, 0.0])
    cmd = mix(u, KT, KQ, ARM, 1.202)
    out = allocation(cmd, KT, KQ, ARM)
    assert cmd.max() == pytest.approx(500.0)
    assert out[1] == pytest.approx(u[1], rel=1e-9)
    assert out[0] < u[0]
    # Roll plus a huge yaw: roll kept, yaw reduced to what fits.
    u = np.array([0.67, 3e-3, 0.0, 3e-3])
    out = allocation(mix(u, KT, KQ, ARM, 1.202), KT, KQ, ARM)
    assert out[1] == pytest.approx(u[1], rel=1e-9)
    assert 0 <= out[3] < u[3]
    # Thrust above the 1.202 N limit is clipped.
    assert allocation(mix(np.array([5.0, 0, 0, 0]), KT, KQ, ARM, 1.202), KT, KQ, ARM)[0] == pytest.approx(1.202)
    # An impossible roll command is scaled, direction kept, motors within 10..500.
    cmd = mix(np.array([0.67, 1.0, 0.5, 0.0]), KT, KQ, ARM, 1.202)
    out = allocation(cmd, KT, KQ, ARM)
    assert cmd.min() >= 10 and cmd.max() <= 500
    assert out[2] / out[1] == pytest.approx(0.5, rel=1e-9)


def test_switching_function():
    assert switching(0.3, 0.0) == 1.0 and switching(-0.3, 0.0) == -1.0
    assert switching(0.01, 0.05) == pytest.approx(0.2)
    assert switching(1.0, 0.05) == 1.0


def test_masmc_gain_law_eq47_and_bounds():
    k_m, k_max = 0.5, 5.0
    k = k_m
    k = adapt_gain(k, 1.0, 0.01, 5.0, 0.05, k_m, 0.5, k_max)      # at threshold: rate K_min
    assert k == pytest.approx(k_m + 0.005)
    k2 = adapt_gain(k, 1.0, 0.01, 5.0, 0.05, k_m, 0.5, k_max)     # |s| > mu: grows at K
    assert k2 == pytest.approx(k + 0.05)
    k3 = adapt_gain(k2, 0.0, 0.01, 5.0, 0.05, k_m, 0.5, k_max)    # |s| < mu: shrinks at K
    assert k3 == pytest.approx(k)
    assert adapt_gain(4.99, 10.0, 1.0, 5.0, 0.05, k_m, 0.5, k_max) == k_max
    assert adapt_gain(0.6, 0.0, 1.0, 5.0, 0.05, k_m, 0.5, k_max) == k_m


def _step(controller, variant="boundary_layer"):
    exp = load_experiment(PAPER_DIR / "altitude_step.json")
    params = experiment_params(exp, controller, variant)
    rec = fly(exp.mission, params, exp.perturbation, exp.max_duration_s)
    return rec, evaluate(exp.metrics, rec.samples()), params


@pytest.mark.parametrize("controller", ["masmc", "smc", "pid"])
def test_each_controller_tracks_the_step_and_lands(controller):
    rec, m, _ = _step(controller)
    alt = -rec.state[:, 2]
    t = rec.t_s
    assert rec.completed                                     # landed and disarmed
    assert abs(alt[(t > 15) & (t < 20)] - 1.5).max() < 0.03   # hover holds (PID settles slowest)
    assert np.abs(rec.state[:, 6:8]).max() < 0.05            # level flight


def test_masmc_gain_stays_within_bounds():
    rec, _, params = _step("masmc")
    k = rec.k_a[:, 2]
    assert k.min() >= params.get("SMC_Z_EPS") - 1e-12
    assert k.max() <= params.get("MASMC_Z_KMAX") + 1e-12
    assert k.max() > params.get("SMC_Z_EPS")                 # it did adapt


@pytest.mark.parametrize("variant", ["boundary_layer", "sgn"])
def test_paper_claims_on_the_step(variant):
    """MASMC: ISE and IAE below SMC's and PID's, overshoot below 0.5 % (paper section 4.2)."""
    ms = {c: _step(c, variant)[1] for c in ("masmc", "smc", "pid")}
    for idx in ("ISE", "IAE"):
        assert ms["masmc"][idx] < ms["smc"][idx]
        assert ms["masmc"][idx] < ms["pid"][idx]
    assert ms["masmc"]["overshoot_pct"] < 0.5
