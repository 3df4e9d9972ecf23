"""Data-parallel training under ``torchrun`` with ``DistributedDataParallel``.

``torchrun --nproc_per_node N -m eval.cli train ...`` (or ``python -m torch.distributed.run``)
sets ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK``; :func:`init` then joins the process group (gloo on
CPU, nccl on CUDA). Every rank holds the same model and the same sampler RNG: each draws the same
*global* batch of ``N * batch_size`` windows and trains on its own slice, DDP averages the
gradients, so all ranks take identical Adam steps and the run's RNG state (the checkpoint's) is
rank-independent, which keeps ``--resume`` exact. BatchNorm running statistics are local to a
rank between steps; they are broadcast from rank 0 at every epoch end, before validation and the
checkpoint. Only rank 0 writes files. A single process (no ``WORLD_SIZE``) is a plain run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import torch


@dataclass(frozen=True)
class Dist:
    """rank, world size, local rank and backend ("" = not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str = ""

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init(device: torch.device) -> tuple[Dist, torch.device]:
    """Join the process group when launched by torchrun; the device of this rank."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), device
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return Dist(dist.get_rank(), dist.get_world_size(), local, backend), device


def wrap(model: torch.nn.Module, d: Dist, device: torch.device) -> torch.nn.Module:
    """The module to call for training: DDP around ``model`` when distributed, else ``model``."""
    if not d.active:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)


def shard(batch, d: Dist):
    """This rank's slice of a global batch (a ``dgml.data.Batch``)."""
    if not d.active:
        return batch
    n = batch.target.shape[0] // d.world
    sl = slice(d.rank * n, (d.rank + 1) * n)
    gate = {k: getattr(batch, k)[sl] for k in ("gate_target", "gate_weight")
            if getattr(batch, k, None) is not None}
    return replace(batch, camera=batch.camera[sl], tactile=batch.tactile[sl],
                   target=batch.target[sl], mask=batch.mask[sl], **gate)


def any_rank(flag: bool, d: Dist, device: torch.device) -> bool:
    """True on every rank when ``flag`` is true on any (keeps time-outs in lockstep)."""
    if not d.active:
        return flag
    import torch.distributed as dist

    t = torch.tensor([float(flag)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def sync_buffers(model: torch.nn.Module, d: Dist) -> None:
    """Broadcast every buffer (BN statistics) from rank 0."""
    if not d.active:
        return
    import torch.distributed as dist

    for b in model.buffers():
        dist.broadcast(b, 0)


def weight_spread(model: torch.nn.Module, d: Dist) -> float:
    """Max abs difference of the whole state_dict between this rank and rank 0 over all ranks
    (0.0 when ranks are identical; 0.0 without distribution)."""
    if not d.active:
        return 0.0
    import torch.distributed as dist

    flat = torch.cat([v.detach().float().reshape(-1) for v in model.state_dict().values()])
    ref = flat.clone()
    dist.broadcast(ref, 0)
    diff = (flat - ref).abs().max().reshape(1)
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff.item())


def barrier(d: Dist) -> None:
    if d.active:
        import torch.distributed as dist

        dist.barrier()


def finish(d: Dist) -> None:
    if d.active:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
