"""The object catalog: YAML spec files validated by pydantic models.

The 15 built-in objects mirror the paper's (Sec. IV-A: tapes, wrench, cups, scale, boxes, cans,
wood block, small and large bottles, a triangle); 11 are known (training) and 4 unknown. Users add
objects with their own YAML file holding one spec or a list of specs (``load_specs``).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from eval.errors import EvalError


class SimError(EvalError):
    """Bad simulator input: an object spec, a preset or a configuration value."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Outline(_Frozen):
    """Object outline in its own frame (origin at the centre), mm."""

    kind: Literal["rect", "ellipse", "polygon"]
    size_mm: tuple[float, float] | None = Field(None, description="(width x, height y) for rect/ellipse")
    points_mm: tuple[tuple[float, float], ...] | None = Field(None, description="polygon vertices")

    @model_validator(mode="after")
    def _check(self) -> "Outline":
        if self.kind == "polygon":
            if not self.points_mm or len(self.points_mm) < 3:
                raise ValueError("polygon outline needs points_mm with at least 3 vertices")
        elif self.size_mm is None or min(self.size_mm) <= 0:
            raise ValueError(f"{self.kind} outline needs size_mm: [width, height] > 0")
        return self

    def extent_mm(self) -> tuple[float, float]:
        """(width, height) of the bounding box, mm."""
        if self.kind == "polygon":
            xs, ys = zip(*self.points_mm)
            return 2 * max(map(abs, xs)), 2 * max(map(abs, ys))
        return self.size_mm


class Visual(_Frozen):
    """Procedural visual texture: what the camera sees (gray levels 0-255)."""

    kind: Literal["plain", "print", "label", "grain"]
    base: float = Field(128.0, ge=0, le=255, description="gray level of the surface")
    contrast: float = Field(0.5, ge=0, le=1, description="relative amplitude of prints/labels")
    density: float = Field(1.0, ge=0, le=10, description="prints per 100 mm^2 (print/label)")
    label_fraction: float = Field(0.6, gt=0, le=1, description="label band height / object height")


class Tactile(_Frozen):
    """Procedural height texture: what the gel feels (heights in mm)."""

    kind: Literal["flat", "ridges", "rings", "knurl", "bumps"]
    amplitude_mm: float = Field(0.0, ge=0, le=2, description="pattern amplitude")
    period_mm: float = Field(1.5, gt=0.2, le=50, description="pattern period")
    angle_deg: float = Field(0.0, description="ridge direction (ridges)")
    roughness_mm: float = Field(0.0, ge=0, le=1, description="band-limited random bumps added")


class ObjectSpec(_Frozen):
    """One object: outline, visual texture, tactile surface and flags."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    known: bool = True
    small: bool = Field(False, description="small objects get rotation motions only (paper)")
    description: str = ""
    outline: Outline
    visual: Visual
    tactile: Tactile


def _builtin_files() -> list[Path]:
    root = resources.files("eval.sim.objects")
    return sorted(Path(str(p)) for p in root.iterdir() if str(p).endswith(".yaml"))


def load_specs(path: Path | str) -> list[ObjectSpec]:
    """Specs from one YAML file (a mapping or a list of mappings); clear errors name file and field."""
    path = Path(path)
    from eval.bounds import load_yaml

    data = load_yaml(path, what="object spec")  # size-capped, no aliases
    items = data if isinstance(data, list) else [data]
    specs = []
    for i, item in enumerate(items):
        where = f"{path}" + (f"[{i}]" if isinstance(data, list) else "")
        if not isinstance(item, dict):
            raise SimError(f"{where}: expected a mapping with fields name, outline, visual, tactile")
        try:
            specs.append(ObjectSpec.model_validate(item))
        except ValidationError as exc:
            err = exc.errors()[0]
            field = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise SimError(f"{where}: field '{field}': {err['msg']}") from None
    return specs


def load_catalog(extra: list[Path | str] | tuple = ()) -> dict[str, ObjectSpec]:
    """The built-in objects plus those in ``extra`` YAML files, by name (later files override)."""
    catalog: dict[str, ObjectSpec] = {}
    for path in [*_builtin_files(), *map(Path, extra)]:
        for spec in load_specs(path):
            catalog[spec.name] = spec
    return catalog
