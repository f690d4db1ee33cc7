"""attclf.methods: the one table of names, kinds, variants and labels, one name grammar."""

from __future__ import annotations

import pytest

from attclf import methods


def test_registry_is_the_one_table_of_names_and_kinds():
    import attclf.policies.policies as policies
    from attclf.experiments import config as reproduce
    from attclf.report import run_folder as run

    assert set(methods.POLICY_KINDS) == set(policies.POLICY_KINDS)
    assert (*methods.POLICY_KINDS, *methods.OBSTACLE_KINDS) == methods.LEARNED_KINDS
    assert set(methods.LEARNED_KINDS) == set(policies.LEARNED_KINDS)
    assert methods.OBSTACLE_KINDS == ("att_clf_cbf_state", "att_clf_cbf_image")
    assert policies.IMAGE_KINDS is methods.IMAGE_KINDS and run.POLICY_KINDS is methods.POLICY_KINDS
    assert reproduce.KINDS is methods.POLICY_KINDS
    for kind in methods.LEARNED_KINDS:
        name = methods.controller_name(kind)
        assert methods.policy_kind(name) == kind and methods.policy_kind(name + "+oracle") == kind
        assert (methods.method(name).observation == "image") == (kind in policies.IMAGE_KINDS)
    assert methods.controller_name("att_clf_image") == "att-clf-image"
    assert methods.split_name("att-clf-image+up8") == ("att-clf-image", "up", 8)
    assert methods.split_name("e2e-clf+oracle") == ("e2e-clf", "oracle", None)
    # the modular row: the state policy on a perception stage's estimates, an image controller
    assert methods.PERCEPTION_NAMES == ("att-clf-state",)
    assert methods.split_name("att-clf-state+perception") == ("att-clf-state", "perception", None)
    assert methods.policy_kind("att-clf-state+perception") == "att_clf_state"
    assert methods.observation("att-clf-state+perception@2") == "image"
    assert methods.observation("att-clf-state") == "state" and methods.observation("e2e-clf+up") == "image"
    assert methods.observation("pid") is None
    with pytest.raises(ValueError, match="NAME\\+oracle"):
        methods.split_name("clf+what")
    with pytest.raises(KeyError, match="unknown policy kind"):
        methods.controller_name("pid")


def test_names_labels_and_seeds_share_one_grammar():
    table1 = tuple(m.name for m in methods.METHODS if m.paper_inference_ms is not None or m.name == "e2e-clf-uref")
    assert methods.COMPARISON_NAMES[:len(table1)] == table1 and "cbf-clf" not in methods.COMPARISON_NAMES
    assert set(methods.CONTROLLER_NAMES) - set(methods.COMPARISON_NAMES) == {"cbf-clf", "att-clf-cbf-state",
                                                                             "att-clf-cbf-image"}
    assert methods.label("att-clf-cbf-image") == "att-CLF + CBF (image)"
    assert methods.label("att-clf-image") == "att-CLF (image)"
    assert methods.label("e2e-clf-uref+oracle") == "E2E-CLF + learned u_ref + oracle state"
    assert methods.label("att-clf-cbf-image+oracle") == "att-CLF + CBF (image) + oracle state and obstacles"
    assert methods.label("att-clf-image+up@2") == "att-CLF (image) + UP (seed 2)"
    assert methods.label("att-clf-state+perception@1") == "att-CLF (state) + perception (seed 1)"
    assert methods.label("pid@3") == "pid (seed 3)"
    assert methods.seeded("v-e2e", 0) == "v-e2e" and methods.seeded("v-e2e", 2) == "v-e2e@2"
    assert methods.split_seed("e2e-clf+up8@4") == ("e2e-clf+up8", 4)
    assert methods.split_seed("clf@0") == ("clf@0", 0)  # seeds count from 1; @0 is no seed suffix
    found = methods.find("att-clf-state@1")
    assert found is not None and found.observation == "state" and methods.find("pid") is None
    with pytest.raises(ValueError, match="is not NAME"):
        methods.split_name("clf@1")  # a seeded name is a results.json key, not a controller
    with pytest.raises(KeyError, match="unknown controller"):
        methods.policy_kind("pid")
    # only the base methods carry the paper's Table 1 numbers
    assert methods.method("att-clf-image").paper_mean_deviation_m == 0.218
    assert methods.method("e2e-clf-uref").paper_mean_deviation_m is None
