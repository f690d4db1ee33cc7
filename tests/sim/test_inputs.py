"""Checks of actions and reset options: one line each, naming the car and the value."""

import numpy as np
import pytest

from attclf.dynamics import VehicleParams
from attclf.errors import UserError
from attclf.road import Road
from attclf.sim.inputs import (
    ActionError,
    ResetOptionError,
    check_actions,
    check_options,
    check_start,
)


def test_check_actions_names_the_car_in_a_thousand_in_a_short_line():
    u = np.zeros((1000, 2))
    u[637, 1] = np.nan
    u[900, 0] = np.inf
    with pytest.raises(ActionError) as err:
        check_actions(u, 1000, np.array([7.0, 1.0]))
    assert str(err.value) == "action of car 637 must be finite, got [0.0, nan] (and 1 more cars)"


def test_check_actions_moves_round_off_onto_the_box_and_refuses_more():
    high = np.array([7.0, 1.0])
    out = check_actions(np.array([[7.0 + 5e-7, -1.0 - 5e-7]]), 1, high)
    assert out.tolist() == [[7.0, -1.0]]
    with pytest.raises(ActionError, match=r"^action u_a = 7.01 is outside the action box \[-7, 7\]$"):
        check_actions(np.array([[7.01, 0.0]]), 1, high)
    with pytest.raises(ActionError, match=r"^action must be numbers of shape \(1, 2\), got str$"):
        check_actions("left", 1, high)


@pytest.mark.parametrize("options", ["x", 3, [("d", 1.0)], {"d": 1.0, "e": 2}])
def test_check_options_refuses_what_is_not_a_dict_of_known_keys(options):
    with pytest.raises(ResetOptionError) as err:
        check_options(options, {"d"})
    assert isinstance(err.value, UserError) and "\n" not in str(err.value) and len(str(err.value)) < 200


def test_check_start_names_the_coordinate():
    with pytest.raises(ResetOptionError, match=r"^reset: start v = 30.0 must be in"):
        check_start(np.array([0.0, 0.0, 0.0, 30.0, 0.0]), Road.straight(), VehicleParams())
