"""Typed simulator configuration and the ``paper`` / ``small`` / ``long`` presets."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from eval.sim.catalog import SimError


def _bounded(name: str, value: float, field: str) -> float:
    """``value`` when within the named bound (:mod:`common.bounds`), else a validation error."""
    from common.bounds import exceeded

    msg = exceeded(name, value, field=field)
    if msg:
        raise ValueError(msg)
    return value


class _Cfg(BaseModel):
    # NaN / inf never configure anything (``angle_deg: .nan`` once gave all-zero frames)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _Sized(_Cfg):
    @field_validator("height", "width", check_fields=False)
    @classmethod
    def _side(cls, v: int) -> int:
        return int(_bounded("max_image_side", v, "size"))


class CameraConfig(_Sized):
    height: int = Field(80, ge=8)
    width: int = Field(120, ge=8)
    focal_px: float = Field(64.0, gt=0, description="at 80x120; scaled with the width")
    plane_distance_mm: float = Field(80.0, gt=0)
    noise_std: float = Field(2.5, ge=0)
    blur: float = Field(0.35, ge=0, le=1)
    texture_res_mm: float = Field(0.6, gt=0)


class TactileConfig(_Sized):
    height: int = Field(160, ge=8)
    width: int = Field(120, ge=8)
    mm_per_px: float = Field(0.15, gt=0, description="at 160x120; scaled with the width")
    channels: Literal[1, 3] = 1
    markers: bool = False
    renderer: Literal["shader", "taxim"] = "shader"
    noise_std: float = Field(2.0, ge=0)
    saturation: float = Field(0.3, ge=0, le=1, description="shader, 3 channels: chroma kept")
    shader_lights: Literal["default", "gelsight"] = Field(
        "default", description="shader: 'gelsight' = lighting fitted on a real GelSight's ball presses")
    gel: Literal["default", "real"] = Field(
        "default", description="shader: gel profile (eval.sim.gel); 'real' = fitted on real GelSight "
        "frames, its own pixel noise unless noise_std is set")
    taxim_press_mm: float = Field(1.0, gt=0, le=3, description="taxim: press depth into the gel")
    taxim_shadow: bool = Field(False, description="taxim: cast shadows (3-5x slower on CPU)")
    taxim_batch: int = Field(16, ge=1, le=256, description="taxim: frames per JAX call (fixed)")

    def renderer_options(self) -> dict:
        """Keyword arguments of the chosen backend's constructor beyond geometry and noise."""
        if self.renderer == "taxim":
            return {"press_depth_mm": self.taxim_press_mm, "shadow": self.taxim_shadow,
                    "batch_size": self.taxim_batch}
        opts = {"saturation": self.saturation, "lights": self.shader_lights}
        if self.gel != "default":  # only then: the default renderer's arguments stay as they were
            opts.update(gel=self.gel, profile_noise="noise_std" not in self.model_fields_set)
        return opts


class MotionConfig(_Cfg):
    counts: dict[str, int] = {"translation": 10, "rotation": 10, "combined": 12}
    train_counts: dict[str, int] = {"translation": 6, "rotation": 6, "combined": 8}
    steps: int = Field(150, ge=4, description="steps at rate_hz (about; +-3)")
    rate_hz: float = Field(15.0, gt=0)
    generation_hz: float = Field(30.0, gt=0)
    max_trans_mm: float = Field(30.0, gt=0)
    max_rot_deg: float = Field(40.0, gt=0)
    contact_margin_mm: float = Field(10.0, ge=0, description="sensor centre stays this far inside")
    long: bool = Field(False, description="long back-and-forth grasps (split 'eval' only)")

    @field_validator("rate_hz", "generation_hz")
    @classmethod
    def _rate(cls, v: float) -> float:
        return _bounded("max_rate_hz", v, "rate")

    @field_validator("steps")
    @classmethod
    def _steps(cls, v: int) -> int:
        return int(_bounded("max_steps", v, "steps"))


class SimConfig(_Cfg):
    preset: str = "paper"
    objects: list[str] | None = Field(None, description="catalog names; None = all")
    extra_objects: list[str] = Field([], description="user YAML spec files")
    camera: CameraConfig = CameraConfig()
    tactile: TactileConfig = TactileConfig()
    motion: MotionConfig = MotionConfig()
    pregrasp_std: tuple[float, float, float] = (2.0, 2.0, 0.035)  # mm, mm, rad (2 deg)


def preset(name: str, **tactile_overrides) -> SimConfig:
    """The named preset; ``tactile_overrides`` replace TactileConfig fields (e.g. renderer)."""
    tac = TactileConfig(**tactile_overrides)
    if name == "paper":
        return SimConfig(preset=name, tactile=tac)
    if name == "small":
        motion = MotionConfig(counts={"translation": 2, "rotation": 2, "combined": 2},
                              train_counts={"translation": 1, "rotation": 1, "combined": 1})
        objects = ["tape_a", "box_a", "wood_block", "mustard_bottle", "tape_b", "can_b"]
        return SimConfig(preset=name, objects=objects, tactile=tac, motion=motion)
    if name == "long":
        motion = MotionConfig(counts={"long": 1}, train_counts={}, steps=3000, long=True,
                              max_trans_mm=20.0, max_rot_deg=30.0)
        return SimConfig(preset=name, objects=["tape_a", "box_a", "cup_b"], tactile=tac, motion=motion)
    raise SimError(f"preset {name!r}: expected one of paper, small, long")
