"""The package root: a light import that registers the environment, and its public names."""

import os
import subprocess
import sys

import pytest

import attclf


def test_import_is_light_and_registers_the_env():
    code = ("import sys, attclf, gymnasium\n"
            "heavy = sorted(m for m in ('torch', 'attclf.sim', 'numba', 'casadi') if m in sys.modules)\n"
            "assert not heavy, heavy\n"
            "spec = gymnasium.spec(attclf.ENV_ID)\n"
            "assert spec.entry_point == 'attclf.sim.env:LaneKeepingEnv', spec.entry_point\n"
            "assert spec.vector_entry_point == 'attclf.sim.vec_env:LaneKeepingVecEnv', spec.vector_entry_point\n"
            "print('light')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "light", out.stderr[-2000:]


@pytest.mark.parametrize("name", attclf.__all__)
def test_every_public_name_resolves(name):
    value = getattr(attclf, name)
    assert value is not None
    if name in attclf._LAZY:
        module = sys.modules[attclf._LAZY[name]]
        assert getattr(module, name) is value


def test_unknown_names_raise_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        attclf.nope  # noqa: B018
    assert set(attclf.__all__) <= set(dir(attclf))
