"""``spherefast eval``: the evaluation suite from the command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .detectors import DetectorSpec
from .report import (
    ablation_table,
    markdown_tables,
    overlays,
    plots,
    rim_table,
    target_check,
    write_csv,
)
from .suite import SuiteConfig, aggregate, run_suite

#: Quick run: the baseline, the report's seed ring, our default and the default without
#: its edge-response test (what that test contributes).
QUICK_DETECTORS = (
    DetectorSpec("opencv", None),
    DetectorSpec("constant", "constant"),
    DetectorSpec("no-edge", "default", overrides=(("edge", 0.0),)),
    DetectorSpec("default", "default"),
)
#: Full run: every seed mode of the report, the interpolation control and ablations.
FULL_DETECTORS = (
    DetectorSpec("opencv", None),
    DetectorSpec("circle", "circle"),
    DetectorSpec("constant", "constant"),
    DetectorSpec("linear", "linear"),
    DetectorSpec("lens", "lens"),
    DetectorSpec("planar+shift", "planar", apex_shift=0.7),
    DetectorSpec("planar+shift+merge", "planar", apex_shift=0.7, merge=1.3),
    DetectorSpec("shape+shift", "shape", apex_shift=0.7),
    DetectorSpec("circle+shift+merge", "circle", apex_shift=0.7, merge=1.3, rc12=3.75),
    DetectorSpec("shape+shift+merge", "shape", apex_shift=0.7, merge=1.3, rc12=3.75),
    DetectorSpec("no-edge", "default", overrides=(("edge", 0.0),)),
    DetectorSpec("default", "default"),
)
#: Rim run (``--ablation``): planar FAST, each mask, and the default with one part off
#: (every other part, the automatic mask included, on).
ABLATION_DETECTORS = (
    DetectorSpec("opencv", None),
    DetectorSpec("opencv+auto", None, mask="auto"),
    DetectorSpec("default", "default"),
    DetectorSpec("default+calibration", "default", mask="calibration"),
    DetectorSpec("default+auto", "default", mask="auto"),
    DetectorSpec(
        "planar-ring+auto",
        "default",
        mask="auto",
        overrides=(("ring", "planar"), ("apex_shift", 0.7), ("merge", 1.3)),
    ),
    DetectorSpec("no-shift+auto", "default", mask="auto", overrides=(("apex_shift", 0.0),)),
    DetectorSpec("no-merge+auto", "default", mask="auto", overrides=(("merge", 0.0),)),
    DetectorSpec("no-edge+auto", "default", mask="auto", overrides=(("edge", 0.0),)),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``spherefast eval`` (registered in :data:`spherefast_warp.cli.COMMANDS`).

    The detectors are fixed configurations (:data:`QUICK_DETECTORS`,
    :data:`FULL_DETECTORS`) swept over thresholds and arc lengths, so the single-detector
    flags of ``DetectorConfig`` do not apply here.
    """
    p.add_argument(
        "--quick",
        action="store_true",
        help="a subset: one lens per class, fewer scenes (3-6 min on 2 busy CPU cores)",
    )
    p.add_argument("--out", default="eval_out", help="output folder (tables, CSV, plots)")
    p.add_argument(
        "--ablation",
        action="store_true",
        help="the rim run: real cameras' black borders, every real image set, rim "
        "false positives, masks and the default with one part off (fast9)",
    )
    p.add_argument(
        "--aliased",
        action="store_true",
        help="render the synthetic scenes with one ray per pixel (no anti-aliasing): "
        "staircase edges, as a sharp lens on a sensor without a low-pass filter gives",
    )
    p.add_argument("--thresholds", type=int, nargs="+", default=[25])
    p.add_argument(
        "--n",
        type=int,
        nargs="+",
        default=None,
        dest="arcs",
        help="arc lengths (default: 9 12; 9 with --ablation)",
    )
    p.add_argument("--size", type=int, default=None, help="ideal-lens image size, px")
    p.add_argument("--no-real", action="store_true", help="skip the real checkerboard sets")
    p.add_argument("--no-synthetic", action="store_true", help="skip the rendered scenes")
    p.add_argument("--scenes", nargs="+", choices=("checkerboard", "polygons", "blocks"))
    p.add_argument("--lenses", nargs="+", help="only these lenses or lens classes")


def run(a: argparse.Namespace) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = ABLATION_DETECTORS if a.ablation else QUICK_DETECTORS if a.quick else FULL_DETECTORS
    arcs = a.arcs or ([9] if a.ablation else [9, 12])
    config = SuiteConfig(
        quick=a.quick,
        thresholds=tuple(a.thresholds),
        arcs=tuple(arcs),
        size=a.size or (480 if a.quick else 640),
        real=not a.no_real,
        synthetic=not a.no_synthetic,
        scenes=tuple(a.scenes) if a.scenes else None,
        lenses=tuple(a.lenses) if a.lenses else None,
        borders=a.ablation,
        supersample=1 if a.aliased else 4,
    )
    t0 = time.perf_counter()
    rows, examples = run_suite(specs, config, keep_examples=4 if a.quick else 12)
    agg = aggregate(rows)
    if not agg:
        print(
            "spherefast eval: no cases ran (are the scenes or data sets available?)",
            file=sys.stderr,
        )
        return 1
    names = [s.name for s in specs]
    write_csv(agg, out / "results.csv")
    (out / "rows.json").write_text(json.dumps(rows))
    # the rim run's candidate default carries the automatic mask
    targets, ok = target_check(agg, "default+auto" if a.ablation else "default")
    tables = markdown_tables(agg, names)
    figs = plots(agg, names, out) + overlays(examples, out)
    rim = ""
    if a.ablation:
        n, t = config.arcs[0], config.thresholds[0]
        by_source, pooled = aggregate(rows, by="source"), aggregate(rows, by="data")
        rim = (
            f"## Rim false positives per image (fast{n}, t={t})\n\n"
            f"{rim_table(agg, by_source, n=n, t=t)}\n"
            f"## Ablation\n{ablation_table(pooled, names, n=n, t=t)}\n"
        )
        print(rim)
    kind = "ablation" if a.ablation else "quick" if a.quick else "full"
    kind += ", aliased renders" if a.aliased else ""
    (out / "results.md").write_text(
        f"# spherefast evaluation ({kind}{', quick' if a.quick and a.ablation else ''})\n\n"
        f"{rim}## Targets: {'default+auto' if a.ablation else 'default'} vs planar FAST\n\n"
        f"{targets}\n## Tables\n{tables}"
    )
    print(targets)
    print(
        f"wrote {out / 'results.md'}, {out / 'results.csv'} and {len(figs)} figures "
        f"in {time.perf_counter() - t0:.0f} s; targets {'all met' if ok else 'NOT all met'}"
    )
    return 0
