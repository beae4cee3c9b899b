"""navlearn.codes: the one Outcome, Mode and N_ACTIONS, and what is built from them."""

from __future__ import annotations

import ast
import subprocess
import sys

from navlearn import codes
from navlearn.codes import FAILURES, N_ACTIONS, Mode, Outcome
from navlearn.record import messages as m
from navlearn.sim.robot import ACTION_NAMES, ACTIONS
from navlearn.view.scene import OUTCOME_CODES


def test_the_codes_are_the_recorded_numbers():
    """The values a recording stores (SPEC 5) and the names the layers print."""
    assert [(o.name, int(o)) for o in Outcome] == [
        ("NONE", 0),
        ("REACHED", 1),
        ("COLLIDED", 2),
        ("TIMEOUT", 3),
        ("OUT_OF_FIELD", 4),
    ]
    assert [(x.name, int(x)) for x in Mode] == [
        ("UNSPECIFIED", 0),
        ("POLICY", 1),
        ("GREEDY", 2),
        ("EXPLORE", 3),
    ]
    assert N_ACTIONS == 9 == len(ACTIONS) == len(ACTION_NAMES)
    assert codes.ENDINGS == ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
    assert FAILURES == ("COLLIDED", "TIMEOUT", "OUT_OF_FIELD")


def test_the_protobuf_enums_are_built_from_the_codes():
    """Each enum value of the embedded descriptor has the number of its code."""
    outcome = m.Episode.DESCRIPTOR.enum_types_by_name["Outcome"]
    mode = m.Action.DESCRIPTOR.enum_types_by_name["Mode"]
    assert {v.name: v.number for v in outcome.values} == {
        "OUTCOME_UNSPECIFIED": 0,
        **{o.name: int(o) for o in Outcome if o},
    }
    assert {v.name: v.number for v in mode.values} == {
        "MODE_UNSPECIFIED": 0,
        **{x.name: int(x) for x in Mode if x},
    }
    assert m.OUTCOMES == ("OUTCOME_UNSPECIFIED", "REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
    assert m.MODES == ("MODE_UNSPECIFIED", "POLICY", "GREEDY", "EXPLORE")
    assert OUTCOME_CODES == {"REACHED": 1, "COLLIDED": 2, "TIMEOUT": 3, "OUT_OF_FIELD": 4}


def test_codes_is_a_leaf():
    """navlearn.codes imports no other navlearn module and nothing outside the standard
    library (beyond what ``import navlearn`` itself loads)."""
    probe = (
        "import sys; import navlearn; before = set(sys.modules); import navlearn.codes; "
        "print(sorted(set(sys.modules) - before - {'navlearn.codes'}))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    new = ast.literal_eval(out.stdout)  # a printed list of module names
    assert all(n.split(".")[0] in sys.stdlib_module_names for n in new), new
    assert not [n for n in new if n.startswith("navlearn")], new
