"""Noise seeds by role, disjoint by construction (SPEC §6: verify on seeds never used for tuning).

A run's `--seed s` owns the block [s·10⁶, (s+1)·10⁶) of `cfc_torch` noise seeds, split by role:

    tune    [s·10⁶,           s·10⁶ + 100,000)   minibatches of the optimiser / random search
    check   [s·10⁶ + 100,000, s·10⁶ + 500,000)   verification batches while tuning (selection)
    verify  [s·10⁶ + 500,000, s·10⁶ + 10⁶)       held-out verification and the final table

The offsets are the same for every s, so the tune range of any seed never meets the check or
verify range of any other seed: gains tuned with `--seed 3` verified with `--seed 0` still
see noise they were never tuned on.
"""

from __future__ import annotations

__all__ = ["BLOCK_SIZE", "ROLES", "SeedError", "role_range", "seed_for"]

BLOCK_SIZE = 1_000_000
ROLES: dict[str, tuple[int, int]] = {"tune": (0, 100_000), "check": (100_000, 500_000), "verify": (500_000, 1_000_000)}


class SeedError(ValueError):
    """A seed or batch index outside its range."""


def _check_seed(seed: int) -> None:
    if not isinstance(seed, int) or isinstance(seed, bool) or not (0 <= seed < 2**40):
        raise SeedError(f"seed = {seed!r}; give an int in [0, 2**40)")


def role_range(seed: int, role: str) -> tuple[int, int]:
    """[lo, hi) of the noise seeds of one role."""
    _check_seed(seed)
    if role not in ROLES:
        raise SeedError(f"role = {role!r}; one of {sorted(ROLES)}")
    lo, hi = ROLES[role]
    return seed * BLOCK_SIZE + lo, seed * BLOCK_SIZE + hi


def seed_for(seed: int, role: str, index: int) -> int:
    """The index-th noise seed of a role (one simulate call / batch each)."""
    lo, hi = role_range(seed, role)
    if not (isinstance(index, int) and 0 <= index < hi - lo):
        raise SeedError(f"{role} batch index {index!r} is outside [0, {hi - lo}); the role has {hi - lo} seeds")
    return lo + index
