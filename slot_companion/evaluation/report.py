"""Tables of evaluated rows as Markdown and JSON, with the paper's numbers beside ours.

The paper's numbers (Hua et al., RA-L 2025, Tables I and II; ``../shared/REFERENCES.md``):
Table I mean tr(P) (m^2) and mean distance (m), Table II ATE / RPE (m).
"""

from __future__ import annotations

import json
from pathlib import Path

#: Table I: motion -> {"ot_mpc": (tr P, d), "naive": (tr P, d)}
PAPER_TABLE1 = {
    "station": {"ot_mpc": (3.7e-2, 1.54), "naive": (7.9e-2, 1.59)},
    "line": {"ot_mpc": (4.6e-2, 1.57), "naive": (1.1e-1, 1.56)},
    "ellipse": {"ot_mpc": (3.4e-2, 1.74), "naive": (6.5e-2, 1.70)},
}
#: Table II: scenario number -> {"sl_mpc": (ATE, RPE) or None for Failed, "pampc": ...}
PAPER_TABLE2 = {
    "1": {"sl_mpc": (0.033, 0.056), "pampc": (0.19, 0.39)},
    "2": {"sl_mpc": (0.034, 0.067), "pampc": (0.33, 0.76)},
    "3": {"sl_mpc": (0.027, 0.058), "pampc": None},
}


def _num(x, fmt: str = ".3g", std=None) -> str:
    if x is None:
        return "n/a"
    s = format(x, fmt)
    return s + (f" ± {format(std, fmt)}" if std is not None else "")


def table1_markdown(rows: list[dict]) -> str:
    """Table I: per motion and high level, ours beside the paper's."""
    lines = ["| motion | high level | tr(P) m² | d m | tr(P) / naive | NEES | paper tr(P), d | seeds | failsafe |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        paper = PAPER_TABLE1.get(r["label"], {}).get("naive" if r["high"] == "naive" else "ot_mpc")
        paper_s = f"{paper[0]:.2g}, {paper[1]:.2f}" if paper and r["high"] != "ot_mpc_trace_info" else "-"
        status = ", ".join(s for s in r["exit_status"] if s != "completed") or "none"
        lines.append(
            f"| {r['label']} | {r['high']} | {_num(r['mean_trace_P'], '.3g', r.get('mean_trace_P_std'))} | "
            f"{_num(r['mean_distance_m'], '.2f', r.get('mean_distance_m_std'))} | "
            f"{_num(r.get('trace_P_ratio_to_naive'), '.2f')} | {_num(r['nees'], '.2f', r.get('nees_std'))} | "
            f"{paper_s} | {r['seeds']} | {status} |"
        )
    return "\n".join(lines)


def table2_markdown(rows: list[dict]) -> str:
    """Table II: per scenario and low level; a Failed row shows Failed and no ATE, as the paper does."""
    lines = ["| scenario | low level | ATE m | RPE m | paper ATE / RPE | loc. lost s | NEES | seeds | failed because |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        num = r["label"].split()[0] if r["label"] else ""
        paper = PAPER_TABLE2.get(num, {}).get(r["low"], "-")
        paper_s = "Failed" if paper is None else ("-" if paper == "-" else f"{paper[0]:.3f} / {paper[1]:.3f}")
        if r["failed"]:
            ate = rpe = "Failed"
        else:
            ate, rpe = _num(r["ate_m"], ".3f", r.get("ate_m_std")), _num(r["rpe_m"], ".3f", r.get("rpe_m_std"))
        lines.append(
            f"| {r['label']} | {r['low']} | {ate} | {rpe} | {paper_s} | {_num(r['loc_lost_s'], '.1f')} | "
            f"{_num(r['nees'], '.2f')} | {r['seeds']} | {r['failed_reason'] or '-'} |"
        )
    return "\n".join(lines)


def sweep_markdown(rows: list[dict]) -> str:
    lines = ["| settings | high | low | tr(P) m² | d m | NEES | ATE m | RPE m | failed | seeds |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {' '.join(r['sets']) or '-'} | {r['high']} | {r['low']} | {_num(r['mean_trace_P'])} | "
                     f"{_num(r['mean_distance_m'], '.2f')} | {_num(r['nees'], '.2f')} | {_num(r['ate_m'], '.3f')} | "
                     f"{_num(r['rpe_m'], '.3f')} | {r['failed']} | {r['seeds']} |")  # fmt: skip
    return "\n".join(lines)


MARKDOWN = {"table1": table1_markdown, "table2": table2_markdown, "sweep": sweep_markdown, "run": sweep_markdown}


def write_table(out_dir: Path, name: str, rows: list[dict], command: str, figures: list[str]) -> list[str]:
    """``<name>.md`` (with the command and the figures) and ``<name>.json`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md = [f"# {name}", "", f"Made by `{command}`.", "", MARKDOWN[name](rows), ""]
    if name == "table2":
        md += ["Failed: the localization declared itself lost for more than 2 s in total, or re-anchored once it had "
               "been localized for 1 s without a break, or the flight did not complete "
               "(`slot_companion/evaluation/experiments.py`).", ""]  # fmt: skip
    for f in figures:
        rel = Path(f).relative_to(out_dir) if Path(f).is_relative_to(out_dir) else Path(f)
        md.append(f"![{rel.stem}]({rel.as_posix()})")
    md_path, json_path = out_dir / f"{name}.md", out_dir / f"{name}.json"
    md_path.write_text("\n".join(md) + "\n")
    paper = {"table1": PAPER_TABLE1, "table2": PAPER_TABLE2}.get(name)
    json_path.write_text(json.dumps({"command": command, "rows": rows, "paper": paper}, indent=1) + "\n")
    return [str(md_path), str(json_path)]


def splice_into(readme: Path, name: str, table_md: str, command: str) -> bool:
    """Replace the block between ``<!-- eval NAME -->`` and ``<!-- /eval NAME -->`` in ``readme`` with the
    table and the command that made it; False (file unchanged) when the markers are missing."""
    text = readme.read_text()
    begin, end = f"<!-- eval {name} -->", f"<!-- /eval {name} -->"
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        return False
    block = f"{begin}\n_Generated by `{command}`._\n\n{table_md}\n{end}"
    readme.write_text(text[:i] + block + text[j + len(end):])
    return True
