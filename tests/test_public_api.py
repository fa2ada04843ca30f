"""The public API: every name in ``stiffbayes.__all__`` resolves, float64 is on."""

import jax.numpy as jnp

import stiffbayes as sb


def test_every_public_name_resolves():
    missing = [name for name in sb.__all__ if not hasattr(sb, name)]
    assert missing == []


def test_issue_names_are_public():
    for name in ["Robot", "load_robot", "fk", "joint_frames", "jacobian_base", "jacobian_tool", "ik",
                 "dls_inverse", "StiffbayesError"]:
        assert name in sb.__all__


def test_float64_enabled():
    assert jnp.zeros(1).dtype == jnp.float64
