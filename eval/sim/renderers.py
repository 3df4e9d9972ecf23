"""The tactile renderer by name: the shader (default or a fitted gel profile) or taxim.

Apart from :mod:`eval.sim.tactile` so that the gel profiles, which extend the shader, and the
taxim backend can import the shader without an import cycle."""

from __future__ import annotations

import numpy as np

from eval.sim.catalog import SimError
from eval.sim.gel import ProfiledShaderRenderer
from eval.sim.geometry import TactileGeometry
from eval.sim.tactile import ShaderTactileRenderer, TactileRenderer
from eval.sim.textures import TextureImage


def make_tactile_renderer(name: str, *, geometry: TactileGeometry, texture: TextureImage,
                          rng: np.random.Generator, **kwargs) -> TactileRenderer:
    """The tactile backend called ``name`` ('shader' or 'taxim')."""
    if name == "shader":
        gel = kwargs.pop("gel", "default")
        if gel != "default":  # a fitted gel profile (eval.sim.gel); the default path is unchanged
            return ProfiledShaderRenderer(geometry=geometry, texture=texture, rng=rng, gel=gel, **kwargs)
        return ShaderTactileRenderer(geometry=geometry, texture=texture, rng=rng, **kwargs)
    if kwargs.get("gel", "default") != "default":
        raise SimError(f"gel profile {kwargs['gel']!r}: only the shader renderer has gel profiles")
    if name == "taxim":  # imported here: JAX and the calibration load only when asked for
        from eval.sim.taxim_backend import TaximTactileRenderer

        return TaximTactileRenderer(geometry=geometry, texture=texture, rng=rng, **kwargs)
    raise SimError(f"tactile renderer {name!r}: expected 'shader' or 'taxim'")
