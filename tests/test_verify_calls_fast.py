"""Several batches per simulate call (VerificationSettings.batches_per_call) verify exactly as
one call per batch: the same noise per batch (a tuple of seeds), the same records, counts,
metrics, worst ratios and early stops; a short last batch runs alone."""

import dataclasses

import pytest
import torch

import cfc_torch
from tuning.ledger import Ledger, key_id, verification_key
from tuning.verify import VerificationSettings, as_designs, verify_population

SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
HOT = cfc_torch.Gains.uniform(3, c=5.7, a=2.0, gamma=1.0, sigma=0.1, zeta=200.0)  # |x_3| > kc_3 within 0.01 s
BASE = VerificationSettings(paths=38, batch=8, t_final=0.1, seed=5, level=0.5)  # batches 8, 8, 8, 8, 6


def _strip(report) -> dict:
    d = report.to_dict()
    for k in ("wall_s", "threads", "thread_probe"):
        d.pop(k, None)
    return d


def test_calls_cut_at_the_short_last_batch():
    s = dataclasses.replace(BASE, batches_per_call=3)
    assert [list(s.call(j)) for j in (0, 3, 4)] == [[0, 1, 2], [3], [4]]
    assert [s.batch_paths(j) for j in range(5)] == [8, 8, 8, 8, 6]
    assert list(dataclasses.replace(BASE, batches_per_call=9).call(0)) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="batches_per_call = 0"):
        dataclasses.replace(BASE, batches_per_call=0)


@pytest.mark.parametrize("precision", ["screened", "exact"])
def test_several_batches_per_call_verify_as_one_call_per_batch(ex1, precision):
    s = dataclasses.replace(BASE, precision=precision)
    one = verify_population(ex1, [SAFE, HOT], s)
    assert one[1].violations > 0 and one[0].violations == 0  # the comparison covers violating paths
    many = verify_population(ex1, [SAFE, HOT], dataclasses.replace(s, batches_per_call=3))
    assert [_strip(r) for r in many] == [_strip(r) for r in one]


def test_an_early_stop_inside_a_call_folds_what_one_call_per_batch_folds(ex1):
    s = dataclasses.replace(BASE, early_stop=True, level=0.2)
    one = verify_population(ex1, [SAFE, HOT], s)
    assert one[1].early_stopped and one[1].paths < s.paths and one[0].paths == s.paths
    many = verify_population(ex1, [SAFE, HOT], dataclasses.replace(s, batches_per_call=4))
    assert [_strip(r) for r in many] == [_strip(r) for r in one]


def test_the_ledger_holds_the_same_batches_and_resumes_across_call_sizes(ex1, tmp_path):
    s = dataclasses.replace(BASE, paths=24)
    path_one, path_many = tmp_path / "one.jsonl", tmp_path / "many.jsonl"
    one = verify_population(ex1, [SAFE, HOT], s, ledger=path_one)
    many = verify_population(ex1, [SAFE, HOT], dataclasses.replace(s, batches_per_call=3), ledger=path_many)
    key = verification_key(ex1, as_designs(ex1, [SAFE, HOT]), s, t_final=0.1, dt=ex1.dt)
    a, b = Ledger.open(path_one, key).records, Ledger.open(path_many, key).records
    strip = lambda recs: [{k: v for k, v in r.items() if k != "rerun_f64"} for r in recs]  # noqa: E731
    assert len(a) == 3 and strip(a) == strip(b) and key_id(key) == a[0]["key"]
    assert sum(r["rerun_f64"] for r in a) == sum(r["rerun_f64"] for r in b)
    assert [_strip(r) for r in many] == [_strip(r) for r in one]


def test_a_tuple_of_seeds_is_the_batches_noise_side_by_side():
    eps = cfc_torch.noise.make_noise(1500, 6, 1, seed=(11, 12, 13))
    alone = [cfc_torch.noise.make_noise(1500, 2, 1, seed=b) for b in (11, 12, 13)]
    assert torch.equal(eps, torch.cat(alone, dim=1))
    with pytest.raises(cfc_torch.NoiseError, match="give a multiple of 3 paths"):
        cfc_torch.noise.make_noise(10, 7, 1, seed=(1, 2, 3))
    with pytest.raises(cfc_torch.NoiseError, match="seed = \\(\\)"):
        cfc_torch.noise.make_noise(10, 6, 1, seed=())
