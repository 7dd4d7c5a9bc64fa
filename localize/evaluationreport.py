"""Reports of a retrieval evaluation (:func:`localize.evaluation.evaluate_retrieval`'s output):
the Markdown table, the error histogram and the files written beside the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geotiles.files import atomic_output, atomic_write_text, dumps_json
from geotiles.geodesy import write_geojson

from .evaluation import RIGHT_M


def markdown_table(res: dict, title: str) -> str:
    """A table like the paper's Tables 3 and 4: per district, errors in metres; and, refined,
    precision and recall by confidence."""
    refined = res.get("refine")
    head = "| district | mean (m) | median (m) | p90 (m) | recall 10 / 25 / 100 m |"
    if refined:
        head += " refined mean | refined median | refined p90 | refined recall 10 / 25 / 100 m |"
    lines = [f"### {title}", ""]
    a = res["all"]
    if a.get("evaluated", 0) < a.get("asked", 0):
        lines += [f"{a['evaluated']} of {a['asked']} queries evaluated (the others refused; first: "
                  f"{a['refused'][0]}).", ""]
    lines += [head, "|" + "---|" * (head.count("|") - 1)]

    def cells(s: dict) -> str:
        if not s.get("count"):
            return " - | - | - | - |"
        return (f" {s['mean_m']:.1f} | {s['median_m']:.1f} | {s['p90_m']:.1f} | "
                f"{s['recall_10m']:.0%} / {s['recall_25m']:.0%} / {s['recall_100m']:.0%} |")

    for name, row in list(res["districts"].items()) + [("**all**", res["all"])]:
        lines.append(f"| {name} |" + cells(row["retrieval"]) + (cells(row["refined"]) if refined else ""))
    if refined and res["all"].get("by_confidence"):
        lines += ["", f"Answers kept by confidence (right: within {RIGHT_M:.0f} m):", "",
                  "| confidence at least | kept | precision | recall |", "|---|---|---|---|"]
        for b in res["all"]["by_confidence"]:
            p = "-" if b["precision"] is None else f"{b['precision']:.0%}"
            lines.append(f"| {b['threshold']:.1f} | {b['kept']:.0%} | {p} | {b['recall']:.0%} |")
    return "\n".join(lines) + "\n"


def plot_errors(res: dict, path: str | Path) -> None:
    """A histogram PNG of the per-query errors (metres, log scale), retrieval and refined."""
    from geotiles.imaging import pyplot

    plt = pyplot()

    q = res["queries"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    bins = np.logspace(-1, 4, 41)
    ax.hist(np.clip([x["retrieval_error_m"] for x in q], 0.1, 1e4), bins=bins, alpha=0.6, label="retrieval")
    if res.get("refine"):
        ax.hist(np.clip([x["error_m"] for x in q], 0.1, 1e4), bins=bins, alpha=0.6, label="refined")
    for m in (10, 25, 100):
        ax.axvline(m, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("error (m, geodesic)")
    ax.set_ylabel("queries")
    p = res.get("protocol", {})
    ax.set_title(f"{len(q)} queries, rotate {p.get('rotate', 'none')}, scale error {p.get('scale_error', 0):.0%}")
    ax.legend()
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def write_evaluation(r: dict, path: str | Path) -> Path:
    """Write :func:`evaluate_retrieval`'s output: ``path`` (JSON figures and per-query records),
    the same name with ``.md`` (the table) and ``.png`` (the error histogram), and
    ``positions.geojson`` beside it, each atomically."""
    path = Path(path)
    res = r["results"]
    write_geojson(r["positions"], path.with_name("positions.geojson"), overwrite=True)
    atomic_write_text(path.with_suffix(".md"), markdown_table(res, f"{res['store']['tap']}, {res['store']['window_px']} px"))
    plot_errors(res, path.with_suffix(".png"))
    atomic_write_text(path, dumps_json(res, indent=2) + "\n")
    return path
