"""``spherefast eval-spread``: coverage and repeatability of each ``spread`` mode.

For every rendered case of the suite (:func:`~.cases.synthetic_cases`: each lens class,
each scene) one detector finds every corner (no budget), then keeps ``budget`` of them
with ``spread`` = top, grid and sphere. Measured per mode:

* **coverage**: of the equal-area cells (HEALPix, optical axis at the pole) that hold
  any corner, the fraction that hold a kept keypoint. Two partitions: the sphere mode's
  own cells (``budget / 4`` over the view, :func:`~spherefast_warp.spread.auto_cells`),
  and a finer one (``budget`` cells over the view) that the spread does not know;
* **repeatability** under the suite's rotation pair (and, in full runs, its translation
  pair), with the suite's own measure (:func:`~.metrics.repeatability`, 3 px at the
  axis), every view cut to the same budget with the same mode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from ..detector import SphereFast
from ..keypoints import Keypoints
from ..spread import SpreadField, SpreadPlan
from .cases import Case, synthetic_cases
from .suite import _eta, _rotation_rep, _translation_rep

#: The modes compared, in table order.
MODES = ("top", "grid", "sphere")
#: Colours (BGR) of the picture, per mode.
COLOURS = {"top": (40, 40, 230), "grid": (230, 140, 30), "sphere": (40, 200, 40)}


@dataclass(frozen=True)
class SpreadEvalConfig:
    """What :func:`evaluate_spread` runs.

    Attributes:
        quick: one lens per class, two scenes, no translation pair.
        budget: ``max_keypoints`` of every mode.
        threshold: FAST threshold of the detector (its other options are the defaults).
        size: ideal-lens image size, pixels.
        scenes, lenses: subsets of the suite's (None: its own choice).
        device: Warp device.
    """

    quick: bool = True
    budget: int = 300
    threshold: int = 20
    size: int = 480
    scenes: tuple[str, ...] | None = None
    lenses: tuple[str, ...] | None = None
    device: str | None = None


def _coverage(field: SpreadField, plan: SpreadPlan, every: Keypoints, kept: Keypoints) -> tuple:
    """(cells holding a corner, of those the cells holding a kept keypoint)."""
    cells = set(field.cells_of(plan, every.xy, every.bearings).tolist())
    hit = set(field.cells_of(plan, kept.xy, kept.bearings).tolist()) & cells
    return len(cells), len(hit)


def evaluate_case(case: Case, config: SpreadEvalConfig) -> tuple[list[dict], dict[str, Keypoints]]:
    """Rows (one per mode) of one case, and the kept keypoints per mode (for pictures)."""
    det = SphereFast(case.model, mask=case.mask, threshold=config.threshold, device=config.device)
    every = det.detect(case.image, max_keypoints=10_000_000)
    k = config.budget
    own = det.spread_plan(spread="sphere", max_keypoints=k)
    field = det.spread_field(max_keypoints=k)
    fine = field.plan("sphere", k, k)
    rows, kept = [], {}
    for mode in MODES:
        opts = {"max_keypoints": k, "spread": mode}
        kps = det.detect(case.image, **opts)
        kept[mode] = kps
        cells, hit = _coverage(field, own, every, kps)
        cells_f, hit_f = _coverage(field, fine, every, kps)
        row: dict[str, Any] = {
            "case": case.name,
            "lens": case.lens,
            "lens_class": case.lens_class,
            "mode": mode,
            "budget": k,
            "corners": len(every),
            "kept": len(kps),
            "cells": cells,
            "covered": hit,
            "cells_fine": cells_f,
            "covered_fine": hit_f,
        }
        region = case.region
        if case.image2 is not None:
            rep = _rotation_rep(case, kps, det.detect(case.image2, **opts), region)  # type: ignore[arg-type]
            row.update(rot_n1=rep["all"].n1, rot_n2=rep["all"].n2, rot_matched=rep["all"].n_matched)
        if case.view3 is not None:
            d3 = det.detect(case.view3.image, **opts)
            rep = _translation_rep(case, kps, d3, region)  # type: ignore[arg-type]
            row.update(tr_n1=rep["all"].n1, tr_n2=rep["all"].n2, tr_matched=rep["all"].n_matched)
        rows.append(row)
    det.close()
    return rows, kept


def evaluate_spread(
    config: SpreadEvalConfig, *, progress: TextIO | None = None
) -> tuple[list[dict], list[tuple[Case, dict[str, Keypoints]]]]:
    """Every case's rows, and the first case of each lens class with its keypoints."""
    progress = sys.stderr if progress is None else progress
    cases = synthetic_cases(
        quick=config.quick, size=config.size, scenes=config.scenes, lenses=config.lenses
    )
    rows: list[dict] = []
    examples: list[tuple[Case, dict[str, Keypoints]]] = []
    t0, total = time.perf_counter(), len(cases)
    for i, case in enumerate(cases, start=1):
        case_rows, kept = evaluate_case(case, config)
        rows += case_rows
        if all(c.lens_class != case.lens_class for c, _ in examples):
            examples.append((case, kept))
        elapsed = time.perf_counter() - t0
        print(
            f"[eval-spread] {i:3d} of {total} {case.name:40s} {elapsed:6.1f} s, "
            f"{_eta(elapsed, i, total)} left",
            file=progress,
            flush=True,
        )
    return rows, examples


def aggregate_spread(rows: Iterable[dict]) -> list[dict]:
    """Rows pooled per (lens class, mode): ratios of the summed counts."""
    pooled: dict[tuple[str, str], dict[str, float]] = {}
    for r in rows:
        acc = pooled.setdefault((r["lens_class"], r["mode"]), {"cases": 0})
        acc["cases"] += 1
        for key, value in r.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                acc[key] = acc.get(key, 0) + value
    out = []
    for (cls, mode), c in pooled.items():

        def ratio(a: str, b: str, c: dict = c) -> float:
            return c.get(a, 0) / c[b] if c.get(b) else float("nan")

        def rep(p: str, c: dict = c) -> float:
            den = min(c.get(f"{p}_n1", 0), c.get(f"{p}_n2", 0))
            return c.get(f"{p}_matched", 0) / den if den else float("nan")

        out.append(
            {
                "lens_class": cls,
                "mode": mode,
                "cases": int(c["cases"]),
                "budget": int(c["budget"] // c["cases"]),
                "corners": int(c["corners"]),
                "coverage": ratio("covered", "cells"),
                "coverage_fine": ratio("covered_fine", "cells_fine"),
                "repeatability_rotation": rep("rot"),
                "repeatability_translation": rep("tr"),
            }
        )
    return out


def markdown_table(agg: list[dict]) -> str:
    """The pooled results as a Markdown table, with the target's check per lens class."""

    def f(x: float) -> str:
        return "-" if x != x else f"{x:.3f}"

    lines = [
        "| lens class | mode | cases | budget | corners | coverage (own cells) | "
        "coverage (finer cells) | repeatability (rotation) | repeatability (translation) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for a in agg:
        lines.append(
            f"| {a['lens_class']} | {a['mode']} | {a['cases']} | {a['budget']} | "
            f"{a['corners']} | {f(a['coverage'])} | {f(a['coverage_fine'])} | "
            f"{f(a['repeatability_rotation'])} | {f(a['repeatability_translation'])} |"
        )
    return "\n".join(lines) + "\n"


def target_lines(agg: list[dict]) -> tuple[str, bool]:
    """Issue #19's target per lens class: sphere coverage >= 0.9 where top-K reaches less."""
    by = {(a["lens_class"], a["mode"]): a for a in agg}
    lines, ok = [], True
    for cls in dict.fromkeys(a["lens_class"] for a in agg):
        top, sph = by.get((cls, "top")), by.get((cls, "sphere"))
        if top is None or sph is None:
            continue
        met = sph["coverage"] >= 0.9
        ok &= met
        verdict = "met" if met else "NOT met"
        if top["coverage"] >= 0.9:
            verdict += " (top-K reaches it too: nothing to spread at this budget)"
        lines.append(
            f"- {cls}: coverage sphere {sph['coverage']:.3f} vs top {top['coverage']:.3f} "
            f"(finer cells {sph['coverage_fine']:.3f} vs {top['coverage_fine']:.3f}): {verdict}"
        )
    return "\n".join(lines) + "\n", ok


def picture(case: Case, kept: dict[str, Keypoints], path: Path) -> Path:
    """Three panels of one frame, the keypoints each mode keeps drawn in its colour."""
    panels = []
    for mode in MODES:
        img = cv2.cvtColor(case.image, cv2.COLOR_GRAY2BGR)
        img = (img * 0.6).astype(np.uint8)
        for x, y in kept[mode].xy.tolist():
            cv2.circle(img, (round(x), round(y)), 4, COLOURS[mode], 2, cv2.LINE_AA)
        label = f"{mode}: {len(kept[mode])}"
        cv2.putText(img, label, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, COLOURS[mode], 2)
        panels.append(img)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(panels, axis=1))
    return path


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``spherefast eval-spread`` (registered in :mod:`spherefast_warp.cli`)."""
    p.add_argument(
        "--quick",
        action="store_true",
        help="one lens per class, two scenes, no translation pair (12 min on 2 busy cores; "
        "the full run 42 min)",
    )
    p.add_argument("--out", default="eval_spread_out", help="output folder")
    p.add_argument("--budget", type=int, default=300, help="max_keypoints of every mode")
    p.add_argument("--threshold", type=int, default=20, help="FAST threshold")
    p.add_argument("--size", type=int, default=None, help="ideal-lens image size, px")
    p.add_argument("--scenes", nargs="+", choices=("checkerboard", "polygons", "blocks"))
    p.add_argument("--lenses", nargs="+", help="only these lenses or lens classes")
    p.add_argument("--picture", default=None, help="also write the picture here (PNG)")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA when present)")


def run(a: argparse.Namespace) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config = SpreadEvalConfig(
        quick=a.quick,
        budget=a.budget,
        threshold=a.threshold,
        size=a.size or (320 if a.quick else 480),
        scenes=tuple(a.scenes) if a.scenes else None,
        lenses=tuple(a.lenses) if a.lenses else None,
        device=a.device,
    )
    t0 = time.perf_counter()
    rows, examples = evaluate_spread(config)
    if not rows:
        print("spherefast eval-spread: no cases ran", file=sys.stderr)
        return 1
    agg = aggregate_spread(rows)
    (out / "rows.json").write_text(json.dumps(rows))
    table = markdown_table(agg)
    targets, ok = target_lines(agg)
    fisheye = next((e for e in examples if e[0].lens_class.startswith("ideal-190")), examples[0])
    pics = [picture(*fisheye, out / "spread_modes.png")]
    if a.picture:
        pics.append(picture(*fisheye, Path(a.picture)))
    (out / "results.md").write_text(
        f"# spread modes ({'quick' if a.quick else 'full'}, budget {config.budget}, "
        f"t={config.threshold})\n\n## Target: sphere coverage >= 0.9\n\n{targets}\n"
        f"## Table\n\n{table}"
    )
    print(table)
    print(targets)
    print(
        f"wrote {out / 'results.md'} and {', '.join(map(str, pics))} in "
        f"{time.perf_counter() - t0:.0f} s; target {'met' if ok else 'NOT met'} everywhere"
    )
    return 0
