"""DGML as a streaming :class:`fusion.protocols.Estimator`: frames in, ``Measurement``s out.

The network (:class:`dgml.model.DGMLNet`) runs one step per frame with its LSTM state carried
(``DGMLNet.step``). Windows follow the checkpoint's mode:

- ``windowed`` (state reset every ``W`` steps, output = change since the window's first step
  ``i0``): windows **overlap by one step** (``i0 = 0, W-1, 2(W-1), ...``: after a reset the new
  window re-reads the previous window's last frame as its first step), so consecutive window
  measurements chain with no unobserved step between them (as ``eval.experiments.dgml_predictor``).
- ``paper`` (state carried through the grasp, output = change since grasp start): ``i0 = 0``
  forever.

Emission (``emit``): ``"window"`` (default) emits at each window end the span ``i0 -> t``
(``paper`` mode: ``0 -> t`` every ``W - 1`` steps). Window measurements of ``windowed`` mode are
disjoint, so a tracker may treat them as independent BetweenFactors. ``"partial"`` emits at every
step the partial-window change ``i0 -> t``: the freshest estimate for a planner, but successive
measurements share their start and most of their inputs, so a tracker fusing all of them as
independent factors is over-confident (use it with a tracker that keeps only the latest, or for
display). ``paper`` mode measurements all start at 0 and are never independent.

Covariance: ``GateCovarianceModel.covariance(alpha=mean alpha over the span's steps, beta=...,
span=t - i0)``, stored in the checkpoint under ``"gate_covariance"`` by ``inhand calibrate``.
Without one a documented **residual-based default** is used: ``DEFAULT_VARIANCES`` (per step,
growing linearly with span), derived from the validation L1 errors stored in the checkpoint's
history when present (mean L1 ``m`` of a Laplace-like error -> variance ``2 m^2``, per axis);
``calibrated`` is False and ``extras["calibrated"] = 0`` say so.

Bad input never raises: a missing, wrongly shaped or non-finite frame is replaced by the
training mean intensity (NaN pixels of a float frame are replaced alone), counted in
``extras["bad_steps"]``, and the covariance is multiplied by ``1 + BAD_STEP_INFLATION * bad /
span``. A non-finite network output yields no measurement (``None``) and resets the window.
A blind modality (noise, blackout) and a gel that has lost contact (its imprint faded against
the grasp's first gel frame, :class:`estimators.quality.ContactMonitor`) are flagged in the
measurement's health (``camera_noise`` ..., ``contact_lost``) and make their share of the window
uninformative (``BLIND_INFLATION``, ``CONTACT_INFLATION``): the clean-trained gate reacts to
neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, FrozenSet, Mapping

import numpy as np
import torch

from common.preprocess import resize, to_gray
from estimators import quality as ql
from estimators.chain_calibration import ChainTerm
from estimators.errors import EstimatorError
from fusion import se2
from fusion.gate_covariance import GateCovarianceModel
from fusion.protocols import Frame
from fusion.types import Measurement

#: uncalibrated default per-step variances (mm^2, mm^2, rad^2) when a checkpoint has no
#: gate model and no validation history: per-step std 0.5 mm, 0.5 mm, 0.5 deg
DEFAULT_VARIANCES = (0.25, 0.25, float(np.radians(0.5)) ** 2)
BAD_STEP_INFLATION = 10.0
#: variance factor of a window whose every step had a blind modality (noise, blackout; scaled by
#: the blind share): 1e4 (std x100) makes such a window uninformative. The clean-trained gate
#: does not react to a failed modality, so its output there is not a measurement (fault matrix,
#: ``inhand demo``: camera replaced by noise, fused 7.1 mm with x11 vs 4.7 mm for the classical
#: graph). A model whose gate does react gets a per-modality setting recorded with its
#: calibration instead (``dgml-ca``: ``estimators/calibration/sim-learned.json``, derived on
#: eval_known: camera 2.83, tactile 0; :meth:`DGMLEstimator.set_blind_inflation`).
BLIND_INFLATION = 1e4
#: variance factor of a window whose every tactile step had lost contact (the imprint faded,
#: :class:`estimators.quality.ContactMonitor`; scaled by the share of such steps): the same 1e4
#: as a blind modality, derived, not fitted. The network was trained on grasps in contact
#: throughout; a gel without contact is outside its training data and the clean-trained gate
#: does not react to it (alpha 0.869 vs 0.873 on the same windows with contact, 8 eval_unknown
#: grasps), so nothing bounds its output there. Measured on 16 eval_known grasps, contact lost
#: from mid-grasp raises its windows' x error 1.65x (rms 0.72 -> 1.19 mm, NEES 1.09 -> 1.76); on
#: the unknown objects its error is unchanged but biased (y 2.5-6 mm per window on the green
#: bottle, claimed 1.7-2.8) and, with the tactile estimators withheld, it pulls the fused track
#: (docs/robustness.md, "DGML when the gel loses contact"). ``contact_inflation=0``: off.
CONTACT_INFLATION = BLIND_INFLATION
EMITS = ("window", "partial")


def default_gate_model(history: list[dict[str, Any]] | None = None, window: int = 20
                       ) -> GateCovarianceModel:
    """Gate-independent fallback: variances from the best validation L1 errors when known.

    The validation errors are per step of windows of ``window`` steps (mean span ~window/2),
    so the per-step variance is ``2 m^2 / (window / 2)`` with the span law linear."""
    best = min(history, key=lambda h: h.get("val_loss", np.inf)) if history else None
    if not best or "val_acc_trans_mm" not in best:
        return GateCovarianceModel.constant(variances=DEFAULT_VARIANCES)
    m_xy = 0.5 * float(best["val_acc_trans_mm"])  # acc_trans = |dx| + |dy|
    m_th = float(np.radians(best["val_acc_rot_deg"]))
    per = max(window / 2.0, 1.0)
    var = (2 * m_xy ** 2 / per, 2 * m_xy ** 2 / per, 2 * m_th ** 2 / per)
    return GateCovarianceModel.constant(variances=(max(var[0], 1e-6), max(var[1], 1e-6),
                                                   max(var[2], 1e-6)))


def _inference_step(model: Any, fast: bool | str | None, device: str, onnx_graph: Any = None):
    """The streaming step callable for ``fast`` or a stored ``onnx_graph`` (see
    :class:`DGMLEstimator`)."""
    cpu = torch.device(device).type == "cpu"
    if cpu:
        from dgml.fast import tune_allocator

        tune_allocator()
    if onnx_graph is not None and (fast not in (None, "onnx") or not cpu):
        raise EstimatorError(f"onnx_graph {onnx_graph}: runs in onnxruntime on the CPU (fast None "
                             f"or 'onnx', device 'cpu'), got fast={fast!r}, device {device!r}")
    if fast is None and cpu and onnx_graph is None:  # default: onnxruntime where installed, else TorchScript
        try:
            import onnx  # noqa: F401  (the exporter)
            import onnxruntime  # noqa: F401
        except ImportError:
            fast = True
        else:
            fast = "onnx"
    if fast == "onnx" or onnx_graph is not None:  # onnxruntime (the ``onnx`` extra)
        from dgml.onnx_export import graph_step, onnx_step

        try:
            return onnx_step(model, threads=1) if onnx_graph is None else \
                graph_step(model, onnx_graph, threads=1)
        except ImportError:
            what = "fast='onnx'" if onnx_graph is None else "onnx_graph"
            raise EstimatorError(f"{what} needs onnxruntime: pip install 'inhand[onnx]'") from None
        except ValueError as e:  # not a graph, or one built for another model: names the file
            raise EstimatorError(str(e)) from None
    if fast:
        from dgml.fast import fast_step

        return fast_step(model, bf16=fast == "bf16", channels_last=fast == "bf16")
    return model.step


class DGMLEstimator:
    """Streams frames through a DGML model; see the module docstring.

    ``model``: a :class:`dgml.model.DGMLNet` (eval mode is set here); ``gate_model``: the
    calibrated :class:`GateCovarianceModel` or None (residual-based default, ``history`` feeds
    it); ``emit``: ``"window"`` | ``"partial"``; ``step_fn``: optional replacement of
    ``model.step`` with the same signature; ``fast=None`` (default) is ``"onnx"`` on CPU
    where onnx and onnxruntime are installed, else ``True``; ``fast="onnx"``: the step graph in
    onnxruntime on one intra-op thread (the ``onnx`` extra; fastest on CPU, same outputs to
    float rounding, see ``bench/pipeline_speed.py``); ``fast=True`` uses
    :func:`dgml.fast.fast_step` (BN folded, TorchScript; same outputs to float rounding),
    ``fast="bf16"`` the same in bfloat16 autocast
    (about 3x faster on AVX512-BF16/AMX CPUs, outputs change by ~1e-3 of their scale; see
    ``bench/dgml_speed.py``); ``False``: eager ``model.step``. On CPU, construction also sets
    glibc's allocator thresholds (:func:`dgml.fast.tune_allocator`, process-wide) so that the
    activation buffers are not mapped and unmapped every step. ``chain``: the model's
    chained-error term (:class:`estimators.chain_calibration.ChainTerm`, fitted on chained
    residuals of known objects), carried in every measurement's extras so that the trackers
    widen a chain of windows as its errors grow; None: per-window calibration only.
    ``occluded_is_blind``: a camera frame with an occluder counts as a blind step (:meth:`_blind`).
    ``onnx_graph``: a stored step graph of this model for onnxruntime (the int8 one of
    ``inhand export-onnx --int8-data``, :mod:`dgml.quantize`); refused if built for another model."""

    def __init__(self, *, model: Any, gate_model: GateCovarianceModel | None = None,
                 emit: str = "window", name: str = "dgml", device: str = "cpu",
                 history: list[dict[str, Any]] | None = None, step_fn: Any = None,
                 fast: bool | str | None = None,
                 blind_inflation: float | Mapping[str, float] = BLIND_INFLATION,
                 chain: ChainTerm | None = None, contact_inflation: float = CONTACT_INFLATION,
                 occluded_is_blind: bool = True, onnx_graph: str | Path | None = None):
        if emit not in EMITS:
            raise EstimatorError(f"emit: expected one of {EMITS}, got {emit!r}")
        self.model = model.eval().to(device)
        cfg = model.config
        self.mode, self.window = cfg.mode, int(cfg.window)
        if self.mode == "windowed" and self.window < 2:
            raise EstimatorError("windowed DGML needs window >= 2 (windows overlap by one step)")
        self.calibrated = gate_model is not None
        if not (np.isfinite(contact_inflation) and contact_inflation >= 0):
            raise EstimatorError(f"contact_inflation: expected a finite number >= 0, got {contact_inflation!r}")
        self.contact_inflation = float(contact_inflation)
        self.occluded_is_blind = bool(occluded_is_blind)
        self.set_blind_inflation(blind_inflation)
        self.chain = chain
        self.gate_model = gate_model or default_gate_model(history, self.window)
        self.emit, self.name, self.device = emit, name, torch.device(device)
        self.inputs: FrozenSet[str] = frozenset(
            m for m, used in (("camera", model.uses_camera), ("tactile", model.uses_tactile)) if used)
        self._step = step_fn or _inference_step(model, fast, device, onnx_graph)
        self._means = (float(model.input_mean[0]), float(model.input_mean[1]))
        self.health: dict[str, int] = {"bad_frames": 0, "bad_outputs": 0, "contact_lost_frames": 0}
        self._state = None
        self._contact_monitor: ql.ContactMonitor | None = None  # per grasp, from reset()
        self._lost_steps = 0

    def set_blind_inflation(self, value: float | Mapping[str, float]) -> None:
        """A number (default :data:`BLIND_INFLATION`): a blind step is a bad step and its window's
        covariance grows by ``value`` x the blind share. A mapping ``{"camera": c, "tactile": t}``
        (a gate that reacts, e.g. ``dgml-ca``: the setting recorded with its calibration,
        :func:`estimators.learned_chain.learned_for_checkpoint`): a blind step is not a bad step
        and the window's covariance grows by ``1 + c x camera share + t x tactile share`` of
        blind steps, since the gate itself routes around the failed modality."""
        values: tuple[Any, ...]
        by: tuple[float, ...] | None
        if isinstance(value, Mapping):
            if set(value) - {"camera", "tactile"} or not value:
                raise EstimatorError(f"blind_inflation: expected a number or {{'camera': c, "
                                     f"'tactile': t}}, got {dict(value)!r}")
            values = tuple(value.values())
            by = tuple(float(value.get(m, BLIND_INFLATION)) for m in ("camera", "tactile"))
        else:
            values, by = (value,), None
        for v in values:
            try:
                ok = bool(np.isfinite(float(v)) and float(v) >= 0)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise EstimatorError(f"blind_inflation: expected finite numbers >= 0, got {v!r}")
        self._blind_number = 0.0 if by else float(values[0])  # the number rule's factor
        self.blind_inflation: float | dict[str, float] = (
            dict(zip(("camera", "tactile"), by)) if by else self._blind_number)
        self._blind_by_modality = by

    @classmethod
    def from_checkpoint(cls, path: Path | str, **kwargs: Any) -> "DGMLEstimator":
        """Load a checkpoint (a .pt file or a run directory, see
        :func:`dgml.checkpoint.resolve_checkpoint`: calibrated.pt, else best.pt, else last.pt)."""
        from dgml.checkpoint import load_checkpoint, model_from_checkpoint, resolve_checkpoint

        file = resolve_checkpoint(path)
        ckpt = load_checkpoint(file, map_location=kwargs.get("device", "cpu"))
        model = model_from_checkpoint(ckpt, where=str(file))
        gate = ckpt.get("gate_covariance")
        gate_model = GateCovarianceModel.from_dict(dict(gate)) if isinstance(gate, dict) else None
        return cls(model=model, gate_model=gate_model, history=list(ckpt.get("history") or []),
                   **kwargs)

    # -- input ------------------------------------------------------------------------------
    def _prepare(self, image: Any, k: int) -> tuple[torch.Tensor, bool]:
        """One frame -> (1, H, W) uint8 tensor at the preset size, and whether it was bad."""
        p = self.model.config.preset
        hw = p.camera_hw if k == 0 else p.tactile_hw
        fill = np.uint8(min(max(round(self._means[k]), 0), 255))  # np.clip on a scalar: ~10 us
        bad = False
        try:
            a = np.asarray(image)
            if a.dtype != np.uint8:
                a = a.astype(np.float64)
                bad = not np.all(np.isfinite(a))
                a = np.clip(np.nan_to_num(a, nan=float(fill), posinf=255, neginf=0), 0, 255)
                a = a.round().astype(np.uint8)
            if a.ndim not in (2, 3) or a.shape[0] < 1 or a.shape[1] < 1:
                raise ValueError(a.shape)
            a = to_gray(a[None])
            if a.ndim == 4:
                a = a.mean(axis=-1).astype(np.uint8)
            a = resize(a, hw)
        except Exception:  # None, wrong shape or dtype: a constant frame, flagged
            a, bad = np.full((1,) + tuple(hw), fill, np.uint8), True
        else:
            blind = self._blind(a[0], k)
            bad |= blind and self._blind_by_modality is None
            if k == 1 and not blind:
                self._contact(a[0])
        return torch.from_numpy(np.ascontiguousarray(a)).to(self.device), bad

    def _blind(self, img: np.ndarray, k: int) -> bool:
        """Whether the frame of modality ``k`` carries no information (noise, blackout:
        :mod:`estimators.quality`, from the frames alone). Such a step counts as a bad step (its
        window's covariance is inflated) and its flag goes into the measurement's health: the
        clean-trained gate does not react to a failed modality (alpha stays ~0.88), so without
        this the network's output on a noise image was fused at its clean-data covariance. With
        ``occluded_is_blind`` a camera frame with an occluder counts too: the network was
        trained on unoccluded views, and with the camera occluded in bursts its rotation made
        the fused graph 2.37 deg against the classical graph's 1.84 (8 unknown grasps; 1.84
        with this, docs/robustness.md section 10)."""
        q = self._quality[k]
        if q is None:
            q = self._quality[k] = ql.FrameQuality(modality=("camera", "tactile")[k])
            report = q.reset(first=img)
            flags = report.flags if report.blind else ()
        elif k == 0 and self.occluded_is_blind:  # the camera: occluders too (check's block grid)
            flags = tuple(f for f in q.check(img).flags if f in ql.BLIND or f == ql.CAMERA_OCCLUDED)
        else:  # only blindness matters here: the cheap test (same decision as check)
            flags = q.blind_flags(img)
        self._flags.update(flags)
        self._blind_of[k] += int(bool(flags))
        return bool(flags)

    def _contact(self, img: np.ndarray) -> None:
        """Count a tactile step whose imprint has faded (:class:`estimators.quality.ContactMonitor`,
        the grasp's first clean gel frame as the contact reference) and raise ``contact_lost``."""
        if self._contact_monitor is None:
            monitor = ql.ContactMonitor()
            monitor.reset(first=img)
            self._contact_monitor = monitor
        elif self._contact_monitor.lost(img):
            self._flags.add(ql.CONTACT_LOST)
            self._lost_steps += 1
            self.health["contact_lost_frames"] += 1

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, *, first_frame: Frame) -> None:
        """Start a grasp: step ``first_frame.index`` is the first window's first step."""
        self._i0, self._t0 = int(first_frame.index), float(first_frame.stamp)
        self._state = self.model.initial_state(1, self.device)
        self._alphas: list[float] = []
        self._betas: list[float] = []
        self._bad = 0
        self._steps = 0
        self._total = 0  # steps since the grasp start (paper mode's motion-input chunks)
        self._prev: tuple = (None, None)
        self._quality: list = [None, None]  # per-modality frame-quality detectors
        self._flags: set[str] = set()
        self._blind_of = [0, 0]  # blind steps per modality (camera, tactile)
        self._contact_monitor = None
        self._lost_steps = 0  # tactile steps of the window without contact
        self._last = first_frame
        self._feed(first_frame)

    def _feed(self, frame: Frame) -> np.ndarray | None:
        """Run one network step; returns the output (3,) or None when it is non-finite."""
        cam = tac = None
        bad = False
        if self.model.uses_camera:
            cam, b = self._prepare(frame.camera, 0)
            bad |= b
        if self.model.uses_tactile:
            tac, b = self._prepare(frame.tactile, 1)
            bad |= b
        extra = ()
        if self.model.config.preset.motion_input:  # frame difference as a second channel
            # a chunk's first step is its own previous frame (zero difference), as in training:
            # the window start (windowed) or every ``window``-th step (paper mode's TBPTT chunks)
            first = self._steps == 0 if self.mode == "windowed" else self._total % self.window == 0
            extra = (cam, tac) if first else self._prev
            self._prev = (cam, tac)
        with torch.inference_mode():
            out, alpha, beta, self._state = self._step(cam, tac, self._state, *extra)
        self._steps += 1
        self._total += 1
        self._bad += int(bad)
        self.health["bad_frames"] += int(bad)
        if self._steps > 1:  # the window's first step is its reference (output ~ 0)
            self._alphas.append(float(alpha[0]))
            self._betas.append(float(beta[0]))
        y = out[0].double().cpu().numpy()
        return y if np.all(np.isfinite(y)) else None

    def _new_window(self, frame: Frame) -> None:
        """Reset the state and re-read ``frame`` as the next window's first step."""
        self._i0, self._t0 = int(frame.index), float(frame.stamp)
        self._state = self.model.initial_state(1, self.device)
        self._alphas, self._betas, self._bad, self._steps = [], [], 0, 0
        self._flags, self._blind_of, self._lost_steps = set(), [0, 0], 0
        self._feed(frame)

    def update(self, *, frame: Frame) -> Measurement | None:
        """Feed one frame; a Measurement ``i0 -> frame.index`` when one is due, else None."""
        if self._state is None:
            raise EstimatorError("DGMLEstimator.update: call reset(first_frame=...) first")
        if int(frame.index) <= int(self._last.index):
            raise EstimatorError(f"DGMLEstimator.update: frame index {frame.index} is not after "
                                 f"{self._last.index}")
        y = self._feed(frame)
        self._last = frame
        if y is None:
            self.health["bad_outputs"] += 1
            self._new_window(frame)
            return None
        span = int(frame.index) - self._i0
        full = self._steps >= self.window  # W steps read, including the reference step
        due = self.emit == "partial" or full
        m = self._measurement(y, frame, span) if due else None
        if full and self.mode == "windowed":
            self._new_window(frame)
        elif full:  # paper mode: keep the state, next emission W - 1 steps later
            self._steps = 1
        return m

    def _blind_term(self, n_steps: int) -> float:
        """The blind steps' variance term of a window of ``n_steps`` (set_blind_inflation): the
        number rule on all blind steps, or each modality's own factor on its share."""
        if self._blind_by_modality is None:
            return self._blind_number * min(sum(self._blind_of), n_steps) / n_steps
        return sum(f * min(b, n_steps) / n_steps for f, b in zip(self._blind_by_modality, self._blind_of))

    def _measurement(self, y: np.ndarray, frame: Frame, span: int) -> Measurement:
        alpha = float(np.mean(self._alphas)) if self._alphas else 0.5
        beta = float(np.mean(self._betas)) if self._betas else 0.5
        cov = self.gate_model.covariance(alpha=alpha, beta=beta, span=max(span, 1))
        n_steps = max(len(self._alphas), 1)
        cov = cov * (1.0 + BAD_STEP_INFLATION * min(self._bad, n_steps) / n_steps
                     + self._blind_term(n_steps))
        if self._lost_steps:  # apart, so that a window in contact is computed as before, bit for bit
            cov = cov * (1.0 + self.contact_inflation * min(self._lost_steps, n_steps) / n_steps)
        extras = {"alpha": alpha, "beta": beta, "span": float(span), "bad_steps": float(self._bad),
                  "calibrated": float(self.calibrated)}
        if self._lost_steps:
            extras["contact_lost_steps"] = float(self._lost_steps)
        if self.chain is not None:  # chained-error model (estimators.chain_calibration)
            extras.update(self.chain.extras())
        y = y.copy()
        y[2] = float(se2.wrap_angle(y[2]))
        return Measurement(y, cov, self._i0, int(frame.index), self._t0, float(frame.stamp),
                           self.name, extras, health=tuple(sorted(self._flags)))
