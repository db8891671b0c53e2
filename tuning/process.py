"""Process-wide settings that the command lines (tuning.cli) and the benchmarks apply.

The library never calls these: each changes state that every caller in the process shares.
"""

from __future__ import annotations

__all__ = ["allow_recompiles"]


def allow_recompiles(enabled: bool) -> None:
    """Workaround: let torch.compile keep more specialisations per function.

    A run simulates several shapes (minibatch, finite-difference population, check batch,
    verification population, baseline groups); cfc_torch's compiled step is specialised per
    shape and hits dynamo's default limit of 8 recompiles, after which new shapes run without
    the fused kernels (measured: a minibatch iteration then takes ~35 s instead of ~15 s). Raising the
    limit is process-global, so only the command lines do it, not the library.
    """
    if not enabled:
        return
    try:
        import torch._dynamo
    except ImportError:  # no dynamo: nothing compiles, nothing to raise
        return
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name):
            setattr(cfg, name, max(64, getattr(cfg, name)))
