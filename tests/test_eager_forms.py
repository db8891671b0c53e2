"""The step's eager-only forms give what the compiled step's row-by-row forms give."""

from __future__ import annotations

import math

import pytest
import torch

from cfc_torch import _step


@pytest.mark.parametrize("limit", [None, 10.0])
def test_all_ok_on_stacked_rows_equals_row_by_row(limit, monkeypatch):
    rows = (torch.tensor([[0.0, 1.0, math.nan], [2.0, -11.0, 3.0]]),
            torch.tensor([[math.inf, 0.5, 0.5], [1.0, 1.0, -math.inf]]),
            torch.tensor([4.0, 9.0, 10.0]))  # broadcast against the (2, 3) rows, as a shared row is
    stacked = _step._all_ok(rows, limit)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    by_row = _step._all_ok(rows, limit)
    assert stacked.dtype == by_row.dtype == torch.bool and torch.equal(stacked, by_row)
    expected = [[False, True, False], [True, True, False]] if limit is None else \
        [[False, True, False], [True, False, False]]
    assert stacked.tolist() == expected
