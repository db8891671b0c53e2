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


@pytest.mark.parametrize("paths,r,match", [(True, 1, "n_paths = True"), (0, 1, "n_paths = 0"), (2.0, 1, "n_paths = 2.0"),
                                          (2, 0, "r = 0"), (2, True, "r = True"), (2, 1.0, "r = 1.0")])
def test_bad_path_and_channel_counts_are_named(paths, r, match):
    with pytest.raises(NoiseError, match=match):
        NoiseStream(paths, r, 0, dtype=torch.float64, device="cpu")


def test_device_rng_on_the_cpu_is_the_cpu_stream():
    # rng="device" draws with a generator on the simulation's device; on the CPU that is the CPU stream.
    assert torch.equal(make_noise(1500, 3, seed=6, rng="device"), make_noise(1500, 3, seed=6))


@pytest.mark.parametrize("rng", ["gpu", "", None])
def test_bad_rng_is_named(rng):
    with pytest.raises(NoiseError, match="rng = .*'cpu'.*'device'"):
        NoiseStream(2, 1, 0, dtype=torch.float64, device="cpu", rng=rng)


def test_simulate_names_rng_and_given_noise_together():
    import cfc_torch as C

    sc = C.presets.paper_example_1()
    with pytest.raises(NoiseError, match="rng = 'device' applies to seeded noise"):
        C.simulate(sc, sc.paper_gains, t_final=0.002, noise=make_noise(2, 2, seed=0), rng="device")
    with pytest.raises(NoiseError, match="rng = 'gpu'"):
        C.simulate(sc, sc.paper_gains, t_final=0.002, n_paths=2, seed=0, rng="gpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_device_rng_on_a_gpu_is_seeded_there():
    import cfc_torch as C

    a = make_noise(1200, 64, seed=2, device="cuda", rng="device")
    assert a.device.type == "cuda" and a.dtype == torch.float64
    assert torch.equal(a, make_noise(1200, 64, seed=2, device="cuda", rng="device"))
    assert not torch.equal(a.cpu(), make_noise(1200, 64, seed=2))  # another generator: other values
    assert torch.equal(make_noise(1200, 64, seed=2, device="cuda", rng="device", dtype=torch.float32), a.float())
    sc = C.presets.paper_example_1()
    with torch.no_grad():
        res = C.simulate(sc, sc.paper_gains, t_final=0.05, n_paths=64, seed=2, device="cuda", rng="device",
                         record_every=None)
        ref = C.simulate(sc, sc.paper_gains, t_final=0.05, noise=a[:50].cpu(), record_every=None)
    torch.testing.assert_close(res.int_e2.cpu(), ref.int_e2, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("pieces", [(1, BLOCK - 1, BLOCK + 1, 5), (3 * BLOCK,), (2500, 1, 499)])
def test_prefetch_hands_out_the_same_blocks(pieces):
    steps = sum(pieces)
    stream = NoiseStream(4, 2, seed=8, dtype=torch.float64, device="cpu", steps=steps, prefetch=True)
    got = torch.cat([stream.take(k) for k in pieces])
    assert torch.equal(got, _reference(steps, 4, 2, seed=8))
    assert stream._pool is None, "the prefetch thread should stop once the last block is handed out"
    assert stream._drawn == -(-steps // BLOCK), "no block beyond the stream's steps should be drawn"
    with pytest.raises(NoiseError, match=f"take\\(1\\) after {steps} steps: .* steps = {steps}"):
        stream.take(1)


def test_the_steps_limit_counts_steps_not_blocks():
    stream = NoiseStream(2, 1, seed=1, dtype=torch.float64, device="cpu", steps=2500)
    stream.take(2400)
    stream.take(100)
    with pytest.raises(NoiseError, match="made for steps = 2500"):
        stream.take(1)
    with pytest.raises(NoiseError, match="steps = -1"):
        NoiseStream(2, 1, seed=1, dtype=torch.float64, device="cpu", steps=-1)


def test_prefetch_starts_at_the_first_take_only():
    stream = NoiseStream(2, 1, seed=1, dtype=torch.float64, device="cpu", steps=5000, prefetch=True)
    assert stream._pool is None and stream._drawn == 0, "nothing is drawn before the caller asks"
    stream.take(10)
    assert stream._pool is not None


def test_prefetch_during_interpreter_shutdown_draws_in_the_caller(tmp_path):
    # At exit no new threads may start (ThreadPoolExecutor refuses); a seeded stream must still work.
    import subprocess
    import sys

    code = (
        "import atexit, torch\n"
        "from cfc_torch.noise import NoiseStream, make_noise\n"
        "def late():\n"
        "    s = NoiseStream(3, 1, seed=4, dtype=torch.float64, device='cpu', steps=2500, prefetch=True)\n"
        "    got = torch.cat([s.take(1000), s.take(1500)])\n"
        "    print('same' if torch.equal(got, make_noise(2500, 3, seed=4)) else 'differs')\n"
        "atexit.register(late)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0 and res.stdout.strip() == "same", res.stderr


def test_prefetch_closed_midway_keeps_the_sequence():
    stream = NoiseStream(3, 1, seed=5, dtype=torch.float64, device="cpu", prefetch=True)
    first = stream.take(BLOCK)
    stream.close()  # the block being prefetched is kept, the rest drawn in the caller's thread
    rest = stream.take(2 * BLOCK + 3)
    assert torch.equal(torch.cat([first, rest]), _reference(3 * BLOCK + 3, 3, 1, seed=5))


@pytest.mark.slow
def test_simulate_seeded_over_several_blocks_uses_the_stream():
    # simulate draws its seeded noise block by block, the next one in a background thread.
    import cfc_torch as C

    sc = C.presets.paper_example_1()
    steps = 2 * BLOCK + 500
    with torch.no_grad():
        seeded = C.simulate(sc, sc.paper_gains, t_final=steps * 1e-3, n_paths=3, seed=21, record_every=None)
        given = C.simulate(sc, sc.paper_gains, t_final=steps * 1e-3, noise=_reference(steps, 3, 1, seed=21),
                           record_every=None)
    for name in ("int_e2", "peak_x", "int_u2"):
        assert torch.equal(getattr(seeded, name), getattr(given, name)), name


def _noise_threads():
    import threading

    return [t for t in threading.enumerate() if t.name.startswith("cfc-noise") and t.is_alive()]


def test_a_background_draw_error_is_raised_in_the_caller(monkeypatch):
    import threading

    real = torch.randn

    def randn(*args, **kwargs):
        if threading.current_thread().name.startswith("cfc-noise"):
            raise MemoryError("no room for the next block")
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "randn", randn)
    stream = NoiseStream(2, 1, seed=3, dtype=torch.float64, device="cpu", steps=3 * BLOCK, prefetch=True)
    first = stream.take(BLOCK)  # drawn by the caller; block 1 goes to the background thread, which fails
    assert torch.equal(first, _reference(BLOCK, 2, 1, seed=3))
    with pytest.raises(MemoryError, match="no room"):
        stream.take(1)
    with pytest.raises(NoiseError, match="failed while drawing a block .*MemoryError"):
        stream.take(1)  # the generator's position is unknown after a failed draw: no silent second try
    assert not _noise_threads()


def test_the_stream_is_a_context_manager_that_stops_its_thread():
    with NoiseStream(3, 1, seed=2, dtype=torch.float64, device="cpu", steps=4 * BLOCK, prefetch=True) as stream:
        head = stream.take(10)
        assert _noise_threads(), "the next block is drawn in the background"
    assert not _noise_threads()
    # a stream closed mid-way still hands out the same sequence if it is used again
    rest = stream.take(2 * BLOCK)
    assert torch.equal(torch.cat([head, rest]), _reference(2 * BLOCK + 10, 3, 1, seed=2))


def test_simulate_stops_the_noise_thread_when_the_loop_raises():
    import cfc_torch as C

    class PlantBroke(Exception):
        pass

    calls = {"n": 0}
    sc0 = C.presets.paper_example_1()

    def drift(t, x):
        calls["n"] += 1
        if calls["n"] > 20:  # well after the first block is taken and the next one is being drawn
            raise PlantBroke("drift failed at step ~20")
        return C.presets.example_1_drift(t, x)

    import dataclasses

    sc = dataclasses.replace(sc0, plant=dataclasses.replace(sc0.plant, drift=drift))
    with pytest.raises(PlantBroke) as caught, torch.no_grad():
        C.simulate(sc, sc.paper_gains, t_final=3.0, n_paths=2, seed=0, record_every=None)
    # The traceback (held here, as by any caller that handles the error) keeps simulate's frame
    # and its stream alive: only an explicit close stops the thread.
    assert caught.traceback and calls["n"] > 20
    assert not _noise_threads(), "simulate left the stream's background thread running"
