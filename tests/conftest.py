"""Strict numerics for every test: float64 and strict dtype promotion."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def geometry():
    import hapjax as hj

    return hj.default_geometry()
