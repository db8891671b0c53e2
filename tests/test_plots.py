"""The trajectories figure of cfc-tune --plots draws designs with and without their own barrier bounds."""

from __future__ import annotations

import torch

import cfc_torch as C
from tuning.plots import plot_trajectories


def test_trajectories_figure_of_a_design_with_tuned_kb_next_to_the_paper_gains(tmp_path):
    ex1 = C.presets.paper_example_1()
    kb = C.BarrierBounds.from_signal(ex1.kb).scaled(torch.tensor([1.0, 1.3, 1.0], dtype=torch.float64))
    tuned = C.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=12.0).with_kb(kb)
    out = tmp_path / "trajectories.png"
    plot_trajectories(ex1, {"tuned": tuned, "paper": ex1.paper_gains}, out, paths=2, t_final=0.05)
    assert out.stat().st_size > 5_000
