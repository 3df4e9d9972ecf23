"""torch run-time settings for callers that must not import torch themselves (``eval``)."""

from __future__ import annotations


def set_threads(n: int) -> None:
    """torch intra-op CPU threads (at least 1). DGML inference defaults to 1 in the CLI: on a
    loaded 2-core machine two OpenMP threads made a tiny model's sequence 60x slower (24.6 s
    vs 0.40 s, measured)."""
    import torch

    torch.set_num_threads(max(1, int(n)))
