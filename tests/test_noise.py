"""The seeded noise stream: the same ε however it is taken (cfc_torch/noise.py)."""

import pytest
import torch

from cfc_torch._errors import NoiseError
from cfc_torch.noise import BLOCK, NoiseStream, make_noise


def _reference(steps: int, paths: int, r: int, seed: int) -> torch.Tensor:
    """The stream's definition: float64 blocks of BLOCK steps from one generator, in order."""
    gen = torch.Generator().manual_seed(seed)
    blocks = -(-steps // BLOCK)
    return torch.cat([torch.randn(BLOCK, paths, r, generator=gen, dtype=torch.float64) for _ in range(blocks)])[:steps]


def test_one_take_is_the_block_sequence():
    steps = 2 * BLOCK + 17
    assert torch.equal(make_noise(steps, 3, 2, seed=9), _reference(steps, 3, 2, seed=9))


@pytest.mark.parametrize("pieces", [(1, BLOCK - 1, BLOCK + 1, 5), (3 * BLOCK,), (BLOCK, BLOCK, BLOCK), (2500, 1, 499)])
def test_pieces_join_to_the_same_noise(pieces):
    stream = NoiseStream(4, 1, seed=3, dtype=torch.float64, device="cpu")
    got = torch.cat([stream.take(k) for k in pieces])
    assert torch.equal(got, _reference(sum(pieces), 4, 1, seed=3))


def test_float32_is_the_cast_of_float64():
    a = make_noise(1200, 2, seed=4, dtype=torch.float32)
    assert a.dtype == torch.float32
    assert torch.equal(a, make_noise(1200, 2, seed=4).to(torch.float32))


@pytest.mark.parametrize("seed", [-1, 1.5, True, "7"])
def test_bad_seed_is_named(seed):
    with pytest.raises(NoiseError, match="seed"):
        NoiseStream(2, 1, seed, dtype=torch.float64, device="cpu")
