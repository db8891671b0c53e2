"""Shared fixtures. One intra-op thread (NUMERICS.md: faster for small batches, and the
tests share a 2-core machine); the default dtype is left alone, so every check below asks
for float64 explicitly."""

from __future__ import annotations

import pytest
import torch
import torch._inductor.config

import cfc_torch as ct

torch.set_num_threads(1)
# Inductor compiles in this process rather than in a pool of compile workers: with two pytest
# workers on two cores a pool only competes for them (a cold compile of the step: 29 s against 38 s).
torch._inductor.config.compile_threads = 1


@pytest.fixture(scope="session")
def ex1() -> ct.Scenario:
    """Paper example 1 (SPEC §5), a frozen dataclass, so one instance serves every test."""
    return ct.presets.paper_example_1()


@pytest.fixture(scope="session")
def ex2() -> ct.Scenario:
    """Paper example 2 as printed (infeasible kc_3, allow_infeasible=True)."""
    return ct.presets.paper_example_2()


@pytest.fixture(scope="session")
def process_state():
    """What simulate must leave as it found it: compiler stance, warning filters, threads, dynamo's
    recompile limit, the default dtype and the umask. Returns a function that reads them."""
    import os
    import warnings

    import torch._dynamo
    import torch._dynamo.eval_frame

    def read():
        mask = os.umask(0o022)
        os.umask(mask)
        return (repr(torch._dynamo.eval_frame._stance), list(warnings.filters), torch.get_num_threads(),
                torch._dynamo.config.recompile_limit, torch.get_default_dtype(), mask)

    return read


@pytest.fixture
def gen() -> torch.Generator:
    """A fresh CPU generator with a fixed seed (nothing seeds torch globally)."""
    return torch.Generator().manual_seed(20250)


def _fake_compile(fail_cpp: bool = False, fail_python: bool = False):
    """Stands in for torch.compile: returns the eager function, or one that raises like a broken toolchain."""

    def broken(*args, **kwargs):
        raise RuntimeError("C++ compile failed: no compiler (simulated)")

    def compile(fn, **opts):
        cpp = bool(opts.get("options", {}).get("cpp_wrapper"))
        return broken if (fail_cpp if cpp else fail_python) else fn

    return compile


@pytest.fixture
def fake_compiler(monkeypatch):
    """torch.compile replaced, and a fresh engine cache; returns a function to choose the failures."""
    from cfc_torch import _engine

    monkeypatch.setattr(_engine, "_CACHE", type(_engine._CACHE)())

    def use(**fail):
        monkeypatch.setattr(_engine.torch, "compile", _fake_compile(**fail))

    use()
    return use
