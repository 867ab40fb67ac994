"""The paper's Table 1 (Depth L1 and PSNR per method and scene) for each protocol, the mesh metrics
per method and scene (where runs scored their mesh), as Markdown and LaTeX, and the per-run ``table.csv``.

Cells are means over the runs sharing a (variant, scene) pair, e.g. seeds; a grid over other
settings makes rows of its own (:func:`~nerfslam.report.collect.method_label`). ``Avg.`` is the mean
of a method's scene cells, shown only when the method has every scene of the table (an average over
a different set of scenes would not be comparable). The best value of each column is bold (lowest
L1, highest PSNR, compared at the printed precision, ties all bold) when the column has two or more
values.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re

from nerfslam.report.collect import IMAGE_METRICS, MESH, MESH_METRICS, PROTOCOLS, SECTIONS, RunResult, Sweep

PROTOCOL_CAPTIONS = {
    "train_views": "train views (keyframes, refined poses)",
    "held_out": "held-out views (non-keyframes, GT poses Sim(3)-aligned)",
    "novel_views": "novel views (off the camera path, never seen by tracker or mapper, GT poses Sim(3)-aligned)",
    MESH: "mesh of the map against the ground-truth mesh (world frame, both culled to what the keyframes saw)",
}

AVERAGE = "Avg."
MISSING = "—"
STALE_MARK = "†"
"""After a cell (and an average) that holds a run whose rerun failed: see "Stale results" in table.md."""
DECIMALS = 2


@dataclasses.dataclass(frozen=True)
class MetricRow:
    """One row of a method's row pair."""

    key: str
    """Metric key in ``RunResult.metrics[protocol]``."""
    name: str
    """Metric name as printed."""
    unit: str
    lower_is_better: bool

    @property
    def label(self) -> str:
        return f"{self.name} [{self.unit}]"


METRIC_ROWS = (
    MetricRow("depth_l1_cm", "Depth L1", "cm", lower_is_better=True),
    MetricRow("depth_l1_covered_cm", "Depth L1 covered", "cm", lower_is_better=True),
    MetricRow("psnr", "PSNR", "dB", lower_is_better=False),
)
"""A method's rows: Depth L1 over every ground-truth pixel (a hole charged its depth), over the
pixels the method covers, and PSNR (see :func:`nerfslam.eval.metrics.depth_errors`)."""

MESH_ROWS = (
    MetricRow("accuracy_cm", "Accuracy", "cm", lower_is_better=True),
    MetricRow("completion_cm", "Completion", "cm", lower_is_better=True),
    MetricRow("completion_ratio", "Completion ratio", "%", lower_is_better=False),
)
"""A method's rows in the mesh table (see :mod:`nerfslam.eval.mesh_metrics`)."""


def section_rows(section: str) -> tuple[MetricRow, ...]:
    """A method's rows in the table of ``section`` (a protocol, or ``mesh``)."""
    return MESH_ROWS if section == MESH else METRIC_ROWS


@dataclasses.dataclass
class ProtocolTable:
    """Aggregated values of one protocol.

    Attributes:
        protocol: key in ``SECTIONS``: a protocol, or ``mesh``.
        methods: variant labels in sweep order (rows).
        scenes: scene names in sweep order (columns, before ``Avg.``).
        values: ``{(method, metric_key, column): mean}``; absent where no run has the value.
        runs_per_cell: ``{(method, scene): number of runs averaged}``.
        stale: ``(method, scene)`` cells holding a stale run (one whose rerun failed).
    """

    protocol: str
    methods: list[str]
    scenes: list[str]
    values: dict[tuple[str, str, str], float]
    runs_per_cell: dict[tuple[str, str], int]
    stale: set[tuple[str, str]] = dataclasses.field(default_factory=set)

    @property
    def rows(self) -> tuple[MetricRow, ...]:
        """A method's rows in this table."""
        return section_rows(self.protocol)

    def is_stale(self, method: str, column: str) -> bool:
        """Whether the cell (or, for ``Avg.``, any cell of the method) holds a stale run."""
        return any((method, s) in self.stale for s in (self.scenes if column == AVERAGE else [column]))

    @property
    def columns(self) -> list[str]:
        return [*self.scenes, AVERAGE]

    def is_best(self, method: str, row: MetricRow, column: str) -> bool:
        """Whether ``method`` holds the best value of ``column`` for ``row`` (at printed precision)."""
        present = [round(v, DECIMALS) for m in self.methods if (v := self.values.get((m, row.key, column))) is not None]
        mine = self.values.get((method, row.key, column))
        if mine is None or len(present) < 2:
            return False
        best = min(present) if row.lower_is_better else max(present)
        return round(mine, DECIMALS) == best


def _ordered_unique(items: list[str]) -> list[str]:
    return list(dict.fromkeys(items))


def build_tables(runs: list[RunResult]) -> list[ProtocolTable]:
    """One :class:`ProtocolTable` per section (protocol, or ``mesh``) that at least one run has, in
    ``SECTIONS`` order.

    ``runs`` must be in sweep order (as :func:`nerfslam.report.collect.collect_runs` returns them).
    """
    methods = _ordered_unique([r.variant for r in runs])
    scenes = _ordered_unique([r.scene for r in runs])
    tables = []
    for protocol in SECTIONS:
        rows = section_rows(protocol)
        evaluated = [r for r in runs if protocol in r.metrics]
        if not evaluated:
            continue
        values: dict[tuple[str, str, str], float] = {}
        counts: dict[tuple[str, str], int] = {}
        for method in methods:
            for scene in scenes:
                cell_runs = [r for r in evaluated if r.variant == method and r.scene == scene]
                if cell_runs:
                    counts[(method, scene)] = len(cell_runs)
                for row in rows:
                    samples = [r.metrics[protocol][row.key] for r in cell_runs if row.key in r.metrics[protocol]]
                    if samples:
                        values[(method, row.key, scene)] = sum(samples) / len(samples)
            for row in rows:
                per_scene = [values.get((method, row.key, s)) for s in scenes]
                if all(v is not None for v in per_scene):
                    values[(method, row.key, AVERAGE)] = sum(per_scene) / len(per_scene)
        stale = {(r.variant, r.scene) for r in evaluated if r.stale}
        tables.append(ProtocolTable(protocol, methods, scenes, values, counts, stale))
    return tables


def _format(value: float | None, digits: int = DECIMALS) -> str:
    if value is None:
        return MISSING
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:.{digits}f}"


def _averaging_note(table: ProtocolTable) -> str:
    counts = set(table.runs_per_cell.values())
    if not counts or counts == {1}:
        return "one run per cell"
    low, high = min(counts), max(counts)
    return f"each cell is the mean over {low} runs" if low == high else f"each cell is the mean over {low}-{high} runs"


def caption(table: ProtocolTable) -> str:
    """Plain-text caption naming the protocol."""
    if table.protocol == MESH:
        return (f"Mesh accuracy and completion (mean point-to-surface distance, each way, of 100k points sampled "
                f"by area; lower is better) and completion ratio (ground-truth points within 5 cm; higher is "
                f"better) of {PROTOCOL_CAPTIONS[MESH]}; {_averaging_note(table)}; Avg. is the mean over the "
                f"scenes (missing when a scene is); best in bold.")
    return (
        f"Geometric (Depth L1, lower is better) and photometric (PSNR, higher is better) accuracy on "
        f"{PROTOCOL_CAPTIONS[table.protocol]}; Depth L1 over every ground-truth pixel (a hole costs its "
        f"depth), and over the pixels the method covers; {_averaging_note(table)}; Avg. is the mean over "
        f"the scenes (missing when a scene is); best in bold."
    )


def _md_escape(text: str) -> str:
    return text.replace("|", r"\|")


def to_markdown(tables: list[ProtocolTable], sweep: Sweep) -> str:
    """``table.md``: a table per protocol, then the failed and unfinished runs."""
    title = f"# Results: {sweep.experiment}" if sweep.experiment else "# Results"
    out = [title, ""]
    if not tables:
        out += ["No finished run has metrics yet.", ""]
    for table in tables:
        name = PROTOCOL_CAPTIONS[table.protocol]
        out += [f"## {name[0].upper()}{name[1:]}", "", caption(table), ""]
        out.append("| Method | Metric | " + " | ".join(_md_escape(c) for c in table.columns) + " |")
        out.append("|---|---|" + "---:|" * len(table.columns))
        for method in table.methods:
            for i, row in enumerate(table.rows):
                arrow = "↓" if row.lower_is_better else "↑"
                cells = []
                for column in table.columns:
                    text = _format(table.values.get((method, row.key, column)))
                    text = f"**{text}**" if table.is_best(method, row, column) else text
                    cells.append(text + STALE_MARK if table.is_stale(method, column) else text)
                name = f"**{_md_escape(method)}**" if i == 0 else ""
                out.append(f"| {name} | {row.label} {arrow} | " + " | ".join(cells) + " |")
        out.append("")
    if sweep.runs:
        out += trajectory_table(sweep.runs)
        out += timing_table(sweep.runs)
    stale = [r for r in sweep.runs if r.stale]
    if stale:
        out += ["## Stale results", "", f"Cells marked {STALE_MARK} show an earlier finished run: its rerun failed "
                "(error in `runs/<run_id>/failed_attempt/error.txt`).", ""]
        out += [f"- `{r.run_id}`: {r.stale}" for r in stale]
        out.append("")
    if sweep.failed:
        out += ["## Failed runs", ""]
        out += [f"- `{f.run_id}`: {f.message} (see `runs/{f.run_id}/error.txt`)" for f in sweep.failed]
        out.append("")
    if sweep.unfinished:
        out += ["## Unfinished runs", "", "No results.json and no error.txt (still running or killed):", ""]
        out += [f"- `{run_id}`" for run_id in sweep.unfinished]
        out.append("")
    return "\n".join(out)


def trajectory_table(runs: list[RunResult]) -> list[str]:
    """Markdown lines: per run, the keyframe ATE after the mapper (and the tracker's own), the
    Sim(3) scale that aligned the map, and how many views each protocol scored."""
    out = ["## Trajectory and views", "",
           "Keyframe ATE RMSE after Sim(3) alignment (evo's `-as`), as mapped and as tracked; the Sim(3) "
           "scale brings the map to metres; the views each protocol scored.", "",
           "| Method | Scene | ATE [cm] | tracker ATE [cm] | Sim(3) scale | " +
           " | ".join(f"{p} views" for p in PROTOCOLS) + " |",
           "|---|---|---:|---:|---:|" + "---:|" * len(PROTOCOLS)]
    for run in runs:
        views = " | ".join(str(run.views[p]) if p in run.views else MISSING for p in PROTOCOLS)
        out.append(f"| {_md_escape(run.variant)} | {_md_escape(run.scene)} | {_format(run.ate_rmse_cm)} | "
                   f"{_format(run.tracker_ate_rmse_cm)} | {_format(run.sim3_scale, 4)} | {views} |")
    return out + [""]


def timing_table(runs: list[RunResult]) -> list[str]:
    """Markdown lines: per run, the mode and how tracking and mapping kept pace (see
    :func:`nerfslam.engine.trainer.timing`); runs from before the timing block show dashes."""
    out = ["## Timing", "",
           "Tracking fps: frames over the tracking wall time, with whatever ran beside it; mapper steps per "
           "second of mapping (evaluation excluded) while tracking and after; keyframe latency: a keyframe's "
           "arrival to the end of the first mapper step that used it.", "",
           "| Method | Scene | mode | tracking fps | steps/s tracking | steps/s after | latency median [s] | "
           "latency max [s] | frames dropped | wall [s] |",
           "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for run in runs:
        t = run.timing
        rates = t.get("mapping_steps_per_s") or {}
        latency = t.get("keyframe_latency_s") or {}
        dropped = t.get("frames_dropped")
        out.append(f"| {_md_escape(run.variant)} | {_md_escape(run.scene)} | {run.mode or MISSING} | "
                   f"{_format(t.get('tracking_fps'), 1)} | {_format(rates.get('during_tracking'), 2)} | "
                   f"{_format(rates.get('after_tracking'), 2)} | {_format(latency.get('median'), 2)} | "
                   f"{_format(latency.get('max'), 2)} | {MISSING if dropped is None else dropped} | "
                   f"{_format(t.get('wall_s'), 0)} |")
    return out + [""]


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
}


def latex_escape(text: str) -> str:
    """Escape LaTeX's special characters in ``text``."""
    return re.sub(r"[\\&%$#_{}~^]", lambda m: _LATEX_SPECIAL[m.group()], text)


def _latex_value(value: float | None, bold: bool) -> str:
    if value is None:
        return "---"
    text = ("$\\infty$" if value > 0 else "$-\\infty$") if math.isinf(value) else f"{value:.{DECIMALS}f}"
    return f"\\textbf{{{text}}}" if bold else text


def to_latex(tables: list[ProtocolTable], label_prefix: str = "results") -> str:
    """``table.tex``: one booktabs ``table`` per protocol (needs ``booktabs`` and ``multirow``)."""
    out = ["% Generated by nerfslam.report. Needs \\usepackage{booktabs} and \\usepackage{multirow}.", ""]
    slug = re.sub(r"[^A-Za-z0-9]+", "-", label_prefix).strip("-") or "results"
    for table in tables:
        header = " & ".join([""] * 2 + [f"\\texttt{{{latex_escape(s)}}}" for s in table.scenes] + [AVERAGE])
        out += [
            "\\begin{table}[t]",
            "  \\centering",
            "  \\begin{tabular}{ll" + "c" * len(table.columns) + "}",
            "    \\toprule",
            f"    {header} \\\\",
        ]
        for method in table.methods:
            out.append("    \\midrule")
            for i, row in enumerate(table.rows):
                arrow = "$\\downarrow$" if row.lower_is_better else "$\\uparrow$"
                first = f"\\multirow{{{len(table.rows)}}}{{*}}{{\\textbf{{{latex_escape(method)}}}}}" if i == 0 else ""
                cells = [
                    _latex_value(table.values.get((method, row.key, c)), table.is_best(method, row, c))
                    for c in table.columns
                ]
                out.append(f"    {first} & \\textbf{{{row.name}}} [{latex_escape(row.unit)}] {arrow} & " + " & ".join(cells) + " \\\\")
        out += [
            "    \\bottomrule",
            "  \\end{tabular}",
            f"  \\caption{{{latex_escape(caption(table))}}}",
            f"  \\label{{tab:{slug}-{table.protocol.replace('_', '-')}}}",
            "\\end{table}",
            "",
        ]
    return "\n".join(out)


def to_csv(runs: list[RunResult]) -> str:
    """``table.csv``: one row per run and evaluated section (protocol, or ``mesh``).

    Columns: run_id, variant, scene, protocol, psnr, ssim, depth_l1_cm, depth_l1_covered_cm,
    depth_coverage, then accuracy_cm, completion_cm, completion_ratio when any run scored its mesh
    (filled on its ``mesh`` row), then ate_rmse_cm when any run has one, then wall_s; missing values
    are empty cells.
    """
    with_ate = any(r.ate_rmse_cm is not None for r in runs)
    with_mesh = any(MESH in r.metrics for r in runs)
    fields = ["run_id", "variant", "scene", "protocol", *IMAGE_METRICS, *(MESH_METRICS if with_mesh else ())]
    fields += ["ate_rmse_cm"] * with_ate + ["wall_s"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n", restval="")
    writer.writeheader()
    for run in runs:
        for section, keys in SECTIONS.items():
            if section not in run.metrics:
                continue
            row = {"run_id": run.run_id, "variant": run.variant, "scene": run.scene, "protocol": section,
                   **{k: run.metrics[section].get(k, "") for k in keys},
                   "wall_s": "" if run.wall_s is None else run.wall_s}
            if with_ate:
                row["ate_rmse_cm"] = "" if run.ate_rmse_cm is None else run.ate_rmse_cm
            writer.writerow(row)
    return buffer.getvalue()
