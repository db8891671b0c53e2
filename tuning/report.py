"""The tuned-versus-paper table: candidates side by side on the same held-out noise (SPEC §6 names)."""

from __future__ import annotations

from collections.abc import Mapping

from .verify import VerificationReport

__all__ = ["comparison_table", "gains_table"]


def _fmt(v: float | None) -> str:
    if v is None:  # e.g. rms_e over zero paths that did not fail
        return "-"
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-3:
        return f"{v:.3g}"
    return f"{v:.4g}" if abs(v) < 10 else f"{v:.1f}"


def comparison_table(reports: Mapping[str, VerificationReport]) -> str:
    """A plain-text table, one column per candidate (e.g. paper, tuned, random search).

    Rows: rms_e, rms_e_late with its bias (mean e) and spread (sd e) over [T/2, T], max |e|, the
    transient of |e| (overshoot and 2 % settling time of the median path, on a recorded run of a
    few paths; docs/guide.md, "Verification statistics"), violating paths with the time and
    bound of the earliest violation's first hit and the violating paths per channel, violation
    fraction with its one-sided Clopper-Pearson upper bound, rms u, failed fraction, verified.
    Every column ran on the same noise seeds (listed under the table).
    """
    names = list(reports)
    first = next(iter(reports.values()))
    conf = f"{100 * first.confidence:g}%"
    rows = [
        ("rms_e", [_fmt(r.metrics.rms_e) for r in reports.values()]),
        ("rms_e_late", [_fmt(r.metrics.rms_e_late) for r in reports.values()]),
        ("  mean e (bias), late", [_fmt(r.metrics.mean_e_late) for r in reports.values()]),
        ("  sd e, late", [_fmt(r.metrics.sd_e_late) for r in reports.values()]),
        ("max |e|", [_fmt(r.metrics.max_abs_e) for r in reports.values()]),
    ]
    if any(r.metrics.transient_paths for r in reports.values()):
        paths = max(r.metrics.transient_paths or 0 for r in reports.values())
        rows += [
            (f"  |e| overshoot ({paths} paths)", [_fmt(r.metrics.e_overshoot) for r in reports.values()]),
            ("  settling time (2 %)", [_settling(r) for r in reports.values()]),
        ]
    rows += [
        ("violating paths", [f"{r.violations}/{r.paths}" for r in reports.values()]),
        ("  first bound hit", [_first_hit(r) for r in reports.values()]),
        ("  by channel", [_by_channel(r) for r in reports.values()]),
        ("violation fraction", [_fmt(r.violation_fraction) for r in reports.values()]),
        (f"  {conf} upper bound", [_fmt(r.upper) for r in reports.values()]),
        ("rms u", [_fmt(r.metrics.rms_u) for r in reports.values()]),
        ("failed fraction", [_fmt(r.metrics.failed_fraction) for r in reports.values()]),
        (f"verified (bound <= {first.level:g})", ["yes" if r.verified else "no" for r in reports.values()]),
        ("  P(a fresh re-run passes)", [_fmt(r.rerun_pass_probability) if r.rerun_pass_probability is None
                                        else f"{r.rerun_pass_probability:.3f}" for r in reports.values()]),
    ]
    w0 = max(len(r[0]) for r in rows)
    widths = [max(len(n), *(len(r[1][i]) for r in rows)) for i, n in enumerate(names)]
    lines = [" " * w0 + "  " + "  ".join(n.rjust(w) for n, w in zip(names, widths, strict=True))]
    lines.append("-" * len(lines[0]))
    for label, vals in rows:
        lines.append(label.ljust(w0) + "  " + "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True)))
    seeds = first.seeds
    seed_txt = f"{seeds[0]}..{seeds[-1]}" if len(seeds) > 1 else str(seeds[0]) if seeds else "-"
    lines.append(
        f"same held-out noise for every column: {first.paths} paths of {first.t_final:g} s, dt = {first.dt:g}, "
        f"{first.dtype}, seeds {seed_txt} ({first.batch} paths each)"
    )
    return "\n".join(lines)


def _settling(r: VerificationReport) -> str:
    m = r.metrics
    if m.transient_paths is None:
        return "-"
    return f"> {r.t_final:g} s" if m.e_settling_s is None else f"{_fmt(m.e_settling_s)} s"


def _first_hit(r: VerificationReport) -> str:
    """'0.01 s, x_3' (|x_3| reached kc_3), 'ξ_2' (a barrier), 'failure'; '-' without a violation."""
    m = r.metrics
    if m.first_violation_s is None:
        return "-"
    where = {"kc": f"x_{m.first_violation_channel}", "kb": f"ξ_{m.first_violation_channel}",
             "failure": "failure"}.get(m.first_violation_bound or "", "?")
    return f"{_fmt(m.first_violation_s)} s, {where}"


def _by_channel(r: VerificationReport) -> str:
    m = r.metrics
    if m.violations_by_channel is None or not r.violations:
        return "-"
    return "/".join(str(k) for k in m.violations_by_channel)


def gains_table(gains: Mapping[str, Mapping[str, object]]) -> str:
    """Gains side by side: {name: Gains.to_dict()} -> text."""
    names = list(gains)
    keys = ["c", "a", "gamma", "sigma", "zeta", "zeta_m"]

    def show(v: object) -> str:
        if v is None:
            return "default"
        if isinstance(v, list):
            return "[" + ", ".join(show(x) if isinstance(x, list) else _fmt(float(x)) for x in v) + "]"
        return _fmt(float(v))  # type: ignore[arg-type]

    def kb(g: Mapping[str, object], part: str) -> str:
        table = g.get("kb")
        return "scenario" if table is None else show(table[part])  # type: ignore[index]

    rows = [(k, [show(gains[n].get(k)) for n in names]) for k in keys]
    rows += [(k, ["-" if gains[n].get(k) is None else show(gains[n][k]) for n in names])  # a variant's parameters
             for k in ("k_I", "Gamma", "ell") if any(gains[n].get(k) is not None for n in names)]
    if any(gains[n].get("controller") is not None for n in names):
        rows.insert(0, ("controller", [str((gains[n].get("controller") or {}).get("variant", "paper"))
                                       for n in names]))
    if any(gains[n].get("kb") is not None for n in names):
        rows += [(f"kb {part}", [kb(gains[n], part) for n in names]) for part in ("offset", "amplitude")]
    w0 = max(8, *(len(label) + 2 for label, _ in rows))
    widths = [max(len(n), *(len(r[1][i]) for r in rows)) for i, n in enumerate(names)]
    lines = ["gain".ljust(w0) + "  ".join(n.rjust(w) for n, w in zip(names, widths, strict=True))]
    for label, vals in rows:
        lines.append(label.ljust(w0) + "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True)))
    return "\n".join(lines)
