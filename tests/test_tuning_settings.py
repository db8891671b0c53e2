"""TunerSettings' checks: every bad field is refused with its name, its value and the fix, in table order."""

from __future__ import annotations

import math

import pytest

from tuning.settings import RiskConstraint, TunerSettings


@pytest.mark.parametrize("kwargs,message", [
    ({"iterations": -1}, "TunerSettings.iterations = -1; give an int >= 0"),
    ({"paths": 0}, "TunerSettings.paths = 0; give an int >= 1"),
    ({"paths": True}, "TunerSettings.paths = True; give an int >= 1"),
    ({"check_every": 1.5}, "TunerSettings.check_every = 1.5; give an int >= 0"),
    ({"seed": -2}, "TunerSettings.seed = -2; give an int >= 0"),
    ({"horizon": 0.0}, "TunerSettings.horizon = 0.0; give seconds > 0 (or None for the scenario's)"),
    ({"dt": math.inf}, "TunerSettings.dt = inf; give seconds > 0 (or None for the scenario's)"),
    ({"lr": math.nan}, "TunerSettings.lr = nan; give a learning rate > 0, e.g. 0.05"),
    ({"lr_final": 1.5}, "TunerSettings.lr_final = 1.5; give a fraction in (0, 1]"),
    ({"adam_eps": 0.0}, "TunerSettings.adam_eps = 0.0; give a positive number, e.g. 1e-3 (about the size of the "
                        "gradient entries that matter) or 1e-8 (torch's default)"),
    ({"grad_clip": -1.0}, "TunerSettings.grad_clip = -1.0; give a norm > 0 or None"),
    ({"dtype": "float16"}, "TunerSettings.dtype = 'float16'; choose one of float32, float64"),
    ({"optimizer": "lbfgs"}, "TunerSettings.optimizer = 'lbfgs'; choose one of adam, sgd"),
    ({"grad_checkpoint": 0}, "TunerSettings.grad_checkpoint = 0; give an int >= 1"),
    ({"zeroth_order": ("kappa",)}, "TunerSettings.zeroth_order = ('kappa',): unknown gain(s) ['kappa']; choose from"),
    ({"penalty_cap": math.inf}, "TunerSettings.penalty_growth = 2.0, penalty_cap = inf; give factors >= 1 "
                                "(1: no growth)"),
    ({"margin_floor": 1.0}, "TunerSettings.margin_step = 0.05, margin_floor = 1.0; give fractions in [0, 1)"),
    ({"fd_step": 1.0}, "TunerSettings.fd_step = 1.0; give a step in θ (log-gain) units in (0, 1)"),
    ({"patience": 0}, "TunerSettings.patience = 0; give an int >= 1"),
    ({"frontier_checks": 21}, "TunerSettings.frontier_checks = 21; give a number of checks in 0..20"),
    ({"backtrack": 0.0}, "TunerSettings.backtrack = 0.0; give a learning-rate factor in (0, 1]"),
    ({"claim_power": 1}, "TunerSettings.claim_power = 1; give the least predicted probability"),
    ({"check_tail_level": 1.0}, "TunerSettings.check_tail_level = 1.0; give a probability in (0, 1)"),
    ({"risk": 3}, "TunerSettings.risk = 3; give a RiskConstraint"),
])
def test_a_bad_field_names_itself_its_value_and_the_fix(kwargs, message):
    with pytest.raises(ValueError) as exc:
        TunerSettings(**kwargs)
    assert str(exc.value).startswith(message), str(exc.value)


def test_the_first_failing_check_in_table_order_is_reported():
    with pytest.raises(ValueError, match=r"^TunerSettings.iterations = -1;"):
        TunerSettings(iterations=-1, check_tail_level=2.0, optimizer="x")
    with pytest.raises(ValueError, match=r"^TunerSettings.optimizer = 'x';"):
        TunerSettings(check_tail_level=2.0, optimizer="x")
    with pytest.raises(ValueError, match=r"^TunerSettings.zeroth_order = "):  # between the two tables
        TunerSettings(zeroth_order="kappa", fd_step=2.0)


def test_good_values_pass_and_are_normalised():
    s = TunerSettings(zeroth_order="zeta", risk={"beta": 0.8}, patience=None, grad_clip=None, horizon=None)
    assert s.zeroth_order == ("zeta",) and s.risk == RiskConstraint(beta=0.8)
    assert TunerSettings().to_dict()["iterations"] == 40
