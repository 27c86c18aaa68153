"""The experiment report: the paper's tables with the simulated figures beside the printed numbers.

Input is what the run produced — one ``TrialRecord`` per evaluation rollout — plus the measured
teacher band and the simulator's parameters. Nothing is tuned: each cell is a count or a pooled
ratio over the records, the statistics come from ``experiment.statistics`` and the paper's numbers
(``experiment.paper_values``) stand in their own column.

Single-run tables use the plan's first training seed (the paper's main tables are its seed-42 run);
the multi-seed table summarizes every seed. Exp. 3 counts a trial as *retained* unless the cup was
dropped (the paper's "Retained / Failure" columns).
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from experiment import paper_values as paper
from experiment.metrics import ConditionRegime, EpisodeRegime, TeacherBand, pool, release_time_reduction
from experiment.statistics import BinaryComparison, across_seeds, compare, format_p

OUTCOMES = ("stable", "loose", "drop")
VARIANT_TITLES = {
    "reflex": "Reflex-data",
    "visual_manual": "Visually screened manual-data",
    "contact_manual": "Contact-screened manual-data",
    "reflex_dyn": "Reflex-data + dyn. loss",
}


@dataclass(frozen=True, slots=True)
class TrialRecord:
    """One evaluation rollout as the run recorded it."""

    variant: str
    train_seed: int
    condition: str  # id | ood | disturbance
    arbiter: bool
    trial: int
    scene_seed: int
    outcome: str  # stable | loose | drop
    outcome_source: str  # "simulated panel", "human consensus" or "simulator suggestion"
    regime: EpisodeRegime
    video: str = ""  # link to the rollout's front video (relative to the report), "" if none
    trace_t_s: tuple[float, ...] = ()
    trace_fn_min: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {self.outcome!r}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), allow_nan=True)

    @classmethod
    def from_json(cls, text: str) -> TrialRecord:
        data = json.loads(text)
        data["regime"] = EpisodeRegime(**data["regime"])
        data["trace_t_s"] = tuple(data.get("trace_t_s", ()))
        data["trace_fn_min"] = tuple(data.get("trace_fn_min", ()))
        return cls(**data)


@dataclass(frozen=True)
class ReportInput:
    plan_name: str
    trials: tuple[TrialRecord, ...]
    band: TeacherBand
    band_p10_p90: TeacherBand | None = None
    simulator: dict[str, Any] = field(default_factory=dict)
    sensitivity_note: str = ""
    labels_simulated: bool = True
    step_wall_s: dict[str, float] = field(default_factory=dict)
    main_seed: int | None = None  # the single-run tables' training seed (the plan's first); None: lowest
    evaluation: dict[str, Any] = field(default_factory=dict)  # trial length, schedule, thresholds


# ------------------------------------------------------------------------------------------ cells


@dataclass(frozen=True, slots=True)
class Row:
    title: str
    cells: tuple[str, ...]
    paper: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Table:
    key: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[Row, ...]
    note: str = ""


def _count_text(k: int, n: int) -> str:
    return f"{round(100 * k / n)}% ({k}/{n})" if n else "—"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f}%"


def _sel(trials: Iterable[TrialRecord], variant: str, condition: str, arbiter: bool,
         seed: int | None) -> list[TrialRecord]:
    return [t for t in trials if t.variant == variant and t.condition == condition
            and t.arbiter == arbiter and (seed is None or t.train_seed == seed)]


def _counts(trials: Sequence[TrialRecord]) -> dict[str, int]:
    return {o: sum(t.outcome == o for t in trials) for o in OUTCOMES}


def _regime(trials: Sequence[TrialRecord]) -> ConditionRegime | None:
    return pool([t.regime for t in trials]) if trials else None


def _paper_outcome_cells(key: tuple[str, str, bool]) -> tuple[str, ...]:
    p = paper.OUTCOMES.get(key)
    if p is None:
        return ("—",) * 3
    values = (p.stable, p.loose, p.drop)
    return tuple("not printed" if v is None else _count_text(v, p.trials) for v in values)


def _runtime(arbiter: bool) -> str:
    return "policy + arbiter" if arbiter else "policy-only"


class ReportBuilder:
    def __init__(self, data: ReportInput) -> None:
        self.data = data
        seeds = sorted({t.train_seed for t in data.trials})
        self.main_seed = data.main_seed if data.main_seed is not None else (seeds[0] if seeds else None)
        self.seeds = seeds

    def _main(self, variant: str, condition: str, arbiter: bool) -> list[TrialRecord]:
        return _sel(self.data.trials, variant, condition, arbiter, self.main_seed)

    def outcome_table(self, key: str, title: str, rows: Sequence[tuple[str, str, bool]], note: str) -> Table:
        out = []
        for variant, condition, arbiter in rows:
            trials = self._main(variant, condition, arbiter)
            if not trials:
                continue
            c, n = _counts(trials), len(trials)
            out.append(Row(f"{VARIANT_TITLES.get(variant, variant)}, {_runtime(arbiter)}",
                           tuple(_count_text(c[o], n) for o in OUTCOMES),
                           _paper_outcome_cells((variant, condition, arbiter))))
        return Table(key, title, ("Stable", "Loose", "Drop"), tuple(out), note)

    def exp1a(self) -> Table:
        return self.outcome_table(
            "exp1a", "Experiment 1a: ACT ID deployment",
            [("reflex", "id", False), ("visual_manual", "id", False), ("visual_manual", "id", True)],
            "Rows 1–2 compare training data under policy-only runtime; row 3 adds the arbiter.")

    def exp1c(self) -> Table:
        return self.outcome_table(
            "exp1c", "Experiment 1c: unseen paper cup (OOD)",
            [("reflex", "ood", False), ("visual_manual", "ood", False)],
            "The paper's numbers for this block are π0.5 with 10 trials per row.")

    def contact_screened(self) -> Table:
        rows = []
        for variant in ("reflex", "contact_manual"):
            trials = self._main(variant, "id", False)
            if not trials:
                continue
            r, n = _regime(trials), len(trials)
            assert r is not None
            p = paper.REGIME.get((variant, "id", False))
            p_out = paper.OUTCOMES.get((variant, "id", False))
            rows.append(Row(
                VARIANT_TITLES[variant],
                (f"{_counts(trials)['stable']}/{n}", f"{r.cq_episodes}/{n}", f"{r.near_run_episodes}/{n}",
                 _pct(r.cq_near_pooled)),
                ("—",) * 4 if p is None or p_out is None else (
                    f"{p_out.stable}/{p_out.trials}", f"{p.cq_episodes}/{p.trials}",
                    f"{p.near_run}/{p.trials}", _pct(p.cq_near_teacher))))
        return Table("contact", "Contact-screened controlled ablation (ID, policy-only)",
                     ("Stable", "CQ eps.", "≥10f run", "CQ near teacher"), tuple(rows),
                     "CQ near teacher is pooled over the condition: ΣN / ΣC.")

    def exp2(self) -> Table:
        rows = []
        base = self._main("reflex", "id", False)
        base_r = _regime(base)
        for variant in ("reflex", "reflex_dyn"):
            trials = self._main(variant, "id", False)
            if not trials:
                continue
            r = _regime(trials)
            assert r is not None
            n = len(trials)
            reduction = "—"
            base_s = base_r.mean_time_to_release_s if base_r else None
            if variant != "reflex" and base_s and r.mean_time_to_release_s:
                reduction = _pct(release_time_reduction(r.mean_time_to_release_s, base_s))
            ttr = "—" if r.mean_time_to_release_s is None else (
                f"{r.mean_time_to_release_s:.1f} s ({r.released_episodes}/{n} released)")
            p = paper.REFINEMENT[variant]
            rows.append(Row("ACT " + ("baseline" if variant == "reflex" else "+ dyn. loss"),
                            (f"{r.near_run_episodes}/{n}", _pct(r.onset_occupancy_pooled), ttr, reduction),
                            (f"{p.near_run}/{p.trials}", _pct(p.onset_occupancy), f"{p.time_to_release_s} s",
                             "—" if p.reduction is None else _pct(p.reduction))))
        return Table("exp2", "Experiment 2: dynamics-loss refinement (ID, policy-only)",
                     ("≥10f run", "CQ-onset 3 s near/CQ", "Time to release", "Release-time reduction"),
                     tuple(rows), "Onset occupancy is pooled over the condition's onset windows.")

    def exp3(self) -> Table:
        rows = []
        for arbiter in (False, True):
            trials = self._main("reflex", "disturbance", arbiter)
            if not trials:
                continue
            n, drops = len(trials), _counts(trials)["drop"]
            p = paper.DISTURBANCE_RETAINED[arbiter]
            rows.append(Row(_runtime(arbiter), (_count_text(n - drops, n), _count_text(drops, n)),
                            (_count_text(p, 20), _count_text(20 - p, 20))))
        return Table("exp3", "Experiment 3: randomized disturbance, reflex-data policy",
                     ("Retained", "Failure"), tuple(rows),
                     "Failure = the cup was dropped. The paper's rows are π0.5.")

    def comparisons(self) -> list[tuple[str, BinaryComparison, str]]:
        """(title, comparison, paper p) for every pair the run has data for."""
        out = []

        def stable(variant: str, condition: str, arbiter: bool) -> tuple[int, int] | None:
            trials = self._main(variant, condition, arbiter)
            return (_counts(trials)["stable"], len(trials)) if trials else None

        pairs = [
            ("ACT reflex vs. visually screened manual-data (stable)", ("reflex", "id", False),
             ("visual_manual", "id", False), "4.1 × 10^-7"),
            ("ACT reflex vs. visually screened manual-data + arbiter (stable)", ("reflex", "id", False),
             ("visual_manual", "id", True), "3.3 × 10^-3"),
            ("ACT reflex vs. contact-screened manual-data (stable)", ("reflex", "id", False),
             ("contact_manual", "id", False), "3.9 × 10^-5"),
            ("Paper cup: reflex vs. visually screened manual-data (stable)", ("reflex", "ood", False),
             ("visual_manual", "ood", False), "0.0698 (π0.5)"),
        ]
        for title, a_key, b_key, p_text in pairs:
            a, b = stable(*a_key), stable(*b_key)
            if a and b:
                out.append((title, compare("stable", a[0], a[1], b[0], b[1]), p_text))
        po, arb = self._main("reflex", "disturbance", False), self._main("reflex", "disturbance", True)
        if po and arb:
            out.append(("Disturbance: policy-only vs. arbiter (failure)",
                        compare("failure", _counts(po)["drop"], len(po), _counts(arb)["drop"], len(arb)),
                        "1.23 × 10^-3 (π0.5)"))
        return out

    def binary_table(self) -> Table:
        rows = tuple(Row(title, (c.a.percent(), c.b.percent(), format_p(c.p_value)), (p_text,))
                     for title, c, p_text in self.comparisons())
        return Table("binary", "Key binary comparisons (Wilson 95 % intervals, two-sided Fisher exact)",
                     ("Condition A", "Condition B", "Fisher p"), rows)

    def multiseed(self) -> Table:
        rows = []
        keys = sorted({(t.variant, t.condition, t.arbiter) for t in self.data.trials})
        for variant, condition, arbiter in keys:
            per_seed = [_sel(self.data.trials, variant, condition, arbiter, s) for s in self.seeds]
            per_seed = [ts for ts in per_seed if ts]
            if len(per_seed) < 2:
                continue
            stable = across_seeds([_counts(ts)["stable"] / len(ts) for ts in per_seed])
            drop = across_seeds([_counts(ts)["drop"] / len(ts) for ts in per_seed])
            regimes = [_regime(ts) for ts in per_seed]
            near = [r.cq_near_pooled for r in regimes if r and r.cq_near_pooled is not None]
            onset = [r.onset_occupancy_pooled for r in regimes if r and r.onset_occupancy_pooled is not None]
            rows.append(Row(f"{VARIANT_TITLES.get(variant, variant)}, {condition}, {_runtime(arbiter)}",
                            (str(len(per_seed)), stable.text(100, unit="%"), drop.text(100, unit="%"),
                             across_seeds(near).text(100, unit="%") if near else "—",
                             across_seeds(onset).text(100, unit="%") if onset else "—"), ()))
        return Table("multiseed", "Additional-seed robustness (mean ± sd over training seeds)",
                     ("Seeds", "Stable", "Drop", "CQ near teacher", "CQ-onset 3 s"), tuple(rows),
                     f"Paper, main text: {paper.MULTISEED_TEXT['exp2_onset_act']} (Exp. 2 onset, ACT); "
                     f"{paper.MULTISEED_TEXT['exp3_retention']} (Exp. 3 retention).")

    def tables(self) -> list[Table]:
        return [t for t in (self.exp1a(), self.contact_screened(), self.exp1c(), self.exp2(), self.exp3(),
                            self.binary_table(), self.multiseed()) if t.rows]


# ------------------------------------------------------------------------------------------- html


def _cell(text: str) -> str:
    """Escaped cell text; ``10^-7`` becomes a superscript."""
    return re.sub(r"10\^(-?\d+)", r"10<sup>\1</sup>", html.escape(text))


def _table_html(t: Table) -> str:
    has_paper = any(r.paper for r in t.rows)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    paper_head = '<th class="paper">Paper</th>' if has_paper else ""
    body = []
    for r in t.rows:
        cells = "".join(f"<td>{_cell(c)}</td>" for c in r.cells)
        paper_cell = f'<td class="paper">{_cell(" · ".join(r.paper))}</td>' if has_paper else ""
        body.append(f"<tr><th scope=row>{html.escape(r.title)}</th>{cells}{paper_cell}</tr>")
    note = f"<p class=note>{html.escape(t.note)}</p>" if t.note else ""
    return (f'<section id="{t.key}"><h2>{html.escape(t.title)}</h2><table><thead><tr><th></th>{head}'
            f"{paper_head}</tr></thead><tbody>{''.join(body)}</tbody></table>{note}</section>")


def killer_plot_svg(trials: Sequence[TrialRecord], band: TeacherBand, cq_threshold: float = 1.5,
                    width: int = 760, height: int = 300) -> str:
    """F_n,min over time for the first ID policy-only rollout of each variant, with the onset line
    (the CQ threshold) and the measured teacher band."""
    picks: dict[str, TrialRecord] = {}
    for t in sorted(trials, key=lambda t: (t.train_seed, t.trial)):
        if t.condition == "id" and not t.arbiter and t.trace_fn_min and t.variant not in picks:
            picks[t.variant] = t
    if not picks:
        return "<p>No rollout traces were recorded.</p>"
    t_max = max(max(t.trace_t_s) for t in picks.values()) or 1.0
    finite = [v for t in picks.values() for v in t.trace_fn_min if math.isfinite(v)]
    f_max = max([band.high, cq_threshold, *finite]) * 1.1
    pad = 40

    def x(v: float) -> float:
        return pad + (width - 2 * pad) * v / t_max

    def y(v: float) -> float:
        return height - pad - (height - 2 * pad) * v / f_max

    colours = ["#2b8cbe", "#e34a33", "#31a354", "#756bb1"]
    legend_h = 16 * len(picks)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height + legend_h}" '
             f'role="img" aria-label="F_n,min over time">',
             f'<rect x="{pad}" y="{y(band.high):.1f}" width="{width - 2 * pad}" '
             f'height="{y(band.low) - y(band.high):.1f}" fill="#999" opacity="0.2"/>',
             f'<line x1="{pad}" x2="{width - pad}" y1="{y(cq_threshold):.1f}" y2="{y(cq_threshold):.1f}" '
             f'stroke="#555" stroke-dasharray="4 3"/>',
             f'<text x="{width - pad}" y="{y(cq_threshold) - 4:.1f}" text-anchor="end" font-size="11">'
             f"CQ onset {cq_threshold}</text>",
             f'<text x="{width - pad - 4}" y="{y(band.low) - 4:.1f}" text-anchor="end" font-size="11">'
             f"teacher band {html.escape(band.text())}</text>",
             f'<text x="{pad - 4}" y="{y(0) + 4:.1f}" text-anchor="end" font-size="10">0</text>',
             f'<text x="{pad - 4}" y="{y(band.center) + 4:.1f}" text-anchor="end" font-size="10">'
             f"{band.center:.2f}</text>",
             f'<text x="{x(t_max):.1f}" y="{height - pad + 14}" text-anchor="end" font-size="10">'
             f"{t_max:.1f}</text>",
             f'<line x1="{pad}" x2="{pad}" y1="{pad}" y2="{height - pad}" stroke="#333"/>',
             f'<line x1="{pad}" x2="{width - pad}" y1="{height - pad}" y2="{height - pad}" stroke="#333"/>',
             f'<text x="{width / 2}" y="{height - 8}" text-anchor="middle" font-size="12">time (s)</text>',
             f'<text x="12" y="{height / 2}" font-size="12" transform="rotate(-90 12 {height / 2})" '
             f'text-anchor="middle">F_n,min</text>']
    for i, (variant, t) in enumerate(sorted(picks.items())):
        pts = " ".join(f"{x(a):.1f},{y(b):.1f}" for a, b in zip(t.trace_t_s, t.trace_fn_min, strict=True)
                       if math.isfinite(b))
        colour = colours[i % len(colours)]
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{pts}"/>')
        parts.append(f'<text x="{pad}" y="{height + 16 * i + 4}" fill="{colour}" font-size="12">'
                     f"{html.escape(VARIANT_TITLES.get(variant, variant))}, trial {t.trial}</text>")
    parts.append("</svg>")
    return "".join(parts)


def _trials_html(trials: Sequence[TrialRecord]) -> str:
    rows = []
    for t in sorted(trials, key=lambda t: (t.variant, t.train_seed, t.condition, t.arbiter, t.trial)):
        r = t.regime
        link = f'<a href="{html.escape(t.video)}">video</a>' if t.video else "—"
        rows.append(
            f"<tr><td>{html.escape(VARIANT_TITLES.get(t.variant, t.variant))}</td><td>{t.train_seed}</td>"
            f"<td>{t.condition}</td><td>{_runtime(t.arbiter)}</td><td>{t.trial}</td><td>{t.scene_seed}</td>"
            f"<td>{t.outcome}</td><td>{r.cq_frames}</td><td>{r.longest_near_run}</td>"
            f"<td>{_pct(r.cq_near_fraction)}</td><td>{link}</td></tr>")
    return ("<section id=trials><h2>Every trial</h2><table><thead><tr><th>Variant</th><th>Seed</th>"
            "<th>Condition</th><th>Runtime</th><th>Trial</th><th>Scene seed</th><th>Outcome</th>"
            "<th>CQ frames</th><th>Longest near run</th><th>CQ near</th><th>Episode</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table></section>")


_STYLE = """body{font:14px system-ui,sans-serif;margin:2em auto;padding:0 1.5em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}
th.paper,td.paper{background:#f4f4f4;color:#555}.note{color:#555;font-size:12px}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:.5em 1em}"""


def render_html(data: ReportInput) -> str:
    builder = ReportBuilder(data)
    warn = ("<p class=warn>Outcome labels come from a <b>simulated</b> five-annotator panel "
            "(experiment.simulated_panel: votes from the simulator's suggested outcome through a stated "
            "error model), not from human annotators.</p>") if data.labels_simulated else ""
    band = html.escape(data.band.text())
    alt = f"; p10–p90 variant {html.escape(data.band_p10_p90.text())}" if data.band_p10_p90 else ""
    sim = html.escape(json.dumps(data.simulator, indent=1, sort_keys=True)) if data.simulator else "—"
    steps = "".join(f"<li>{html.escape(k)}: {v:.0f} s</li>" for k, v in data.step_wall_s.items())
    evaluation = html.escape(json.dumps(data.evaluation, indent=1, sort_keys=True))
    return (
        "<!doctype html><html><head><meta charset=utf-8>"
        f"<title>Reflex Station experiment: {html.escape(data.plan_name)}</title><style>{_STYLE}</style>"
        f"</head><body><h1>Experiment report: {html.escape(data.plan_name)}</h1>{warn}"
        "<p>Simulated station. Every figure is what this run produced; the grey column is the paper's "
        "printed number for the same row, for comparison only.</p>"
        f"<p>Teacher band used by the metrics: {band}{alt}. Main tables: training seed "
        f"{builder.main_seed}; seeds run: {builder.seeds}.</p>"
        + "".join(_table_html(t) for t in builder.tables())
        + f"<section id=plot><h2>F_n,min over time</h2>{killer_plot_svg(data.trials, data.band)}</section>"
        + _trials_html(data.trials)
        + (f"<section id=evaluation><h2>Evaluation settings</h2><pre>{evaluation}</pre></section>"
           if data.evaluation else "")
        + f"<section id=sim><h2>Simulator parameters</h2><pre>{sim}</pre>"
        f"<pre class=sens>{html.escape(data.sensitivity_note)}</pre></section>"
        + (f"<section id=time><h2>Wall time per step</h2><ul>{steps}</ul></section>" if steps else "")
        + "</body></html>")


def write_report(data: ReportInput, out_dir: Path) -> Path:
    """Write ``report.html`` into ``out_dir`` atomically (temp file + rename)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / "report.html"
    tmp = target.with_suffix(".html.tmp")
    tmp.write_text(render_html(data), encoding="utf-8")
    tmp.replace(target)
    return target
