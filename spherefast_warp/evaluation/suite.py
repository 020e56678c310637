"""Running the comparison: every detector on every case, metrics per band, aggregated.

Each (case, detector, n, t, budget) gives one row per incidence band plus ``outer`` (the
targets' region, see :mod:`.cases`) of raw counts; :func:`aggregate` sums the counts over
cases of a lens class and derives the ratios, so classes with many images weigh by
corners, not by image. The equal-budget variant compares each detector with the baseline
(the first spec) with both cut to the top-K by score, K = the smaller of their two
counts on that image (rows ``budget="equal"`` for the detector and
``budget="equal:<detector>"`` for the baseline's matching cut).

Rim false positives (``SuiteConfig.borders``): detections within :data:`RIM_PX` (a ring's
reach) of the case's ``border_area``, or outside it, that match no true corner; also
counted within :data:`RIM_WIDE_PX`. Per-image figures divide by ``n_images``.
"""

from __future__ import annotations

import math
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..valid_region import (
    ValidRegion,
    border_distance,
    calibration_region,
    ring_reach_px,
    valid_region,
)
from .cases import Case, Cases, real_cases, synthetic_cases
from .detectors import Detections, DetectorSpec
from .metrics import greedy_match, mask_at, near_border, repeatability, score_detections
from .render import depth_at, transfer_bearings

#: Rim false positives: unmatched detections this close to the border (the reach of the
#: default ring), pixels.
RIM_PX = 4.0
#: ... and within this distance (the issue's first measure), pixels.
RIM_WIDE_PX = 10.0

COUNT_KEYS = (
    "n_true",
    "n_matched",
    "n_ring",
    "n_det",
    "n_det_ok",
    "err_sum",
    "rep_n1",
    "rep_n2",
    "rep_matched",
    "rept_n1",
    "rept_n2",
    "rept_matched",
    "n_images",
    "n_rim",
    "n_rim_wide",
)


@dataclass(frozen=True)
class SuiteConfig:
    quick: bool = True
    thresholds: tuple[int, ...] = (25,)
    arcs: tuple[int, ...] = (9, 12)
    size: int = 640
    real: bool = True
    synthetic: bool = True
    scenes: tuple[str, ...] | None = None
    lenses: tuple[str, ...] | None = None
    #: Rim cases: black outside each real camera's area, every real image set (see
    #: :mod:`.cases`), rim false positives counted.
    borders: bool = False
    #: Rays per pixel side of the synthetic renders (1: aliased edges, see
    #: :func:`.cases.synthetic_cases`).
    supersample: int = 4


def _rotation_rep(case: Case, d: Detections, d2: Detections, valid: np.ndarray) -> dict:
    return repeatability(
        d.bearings,
        d2.bearings,
        model1=case.model,
        model2=case.model,
        tol_rad=3.0 / case.model.focal_px,
        rotation_12=case.rotation_12,
        valid_mask1=valid,
        valid_mask2=valid,
    )


def _translation_rep(case: Case, d: Detections, d3: Detections, valid: np.ndarray) -> dict:
    v1, v3 = case.view1, case.view3
    assert v1 is not None and v3 is not None, "translation cases have a first and a third view"
    b13 = transfer_bearings(d.bearings, depth_at(v1.depth, d.xy), v1, v3)
    b31 = transfer_bearings(d3.bearings, depth_at(v3.depth, d3.xy), v3, v1)
    return repeatability(
        d.bearings,
        d3.bearings,
        model1=case.model,
        model2=case.model,
        tol_rad=3.0 / case.model.focal_px,
        bearings1_in_2=b13,
        bearings2_in_1=b31,
        valid_mask1=valid,
        valid_mask2=valid,
    )


def _rim_counts(case: Case, d: Detections, distance: np.ndarray | None) -> tuple[int, int]:
    """Unmatched detections within :data:`RIM_PX` and :data:`RIM_WIDE_PX` of the border."""
    if distance is None or len(d) == 0:
        return 0, 0
    free = np.ones(len(d), bool)
    free[greedy_match(d.xy, case.gt_xy, 3.0)[0]] = False
    return (
        int((free & near_border(d.xy, distance, RIM_PX)).sum()),
        int((free & near_border(d.xy, distance, RIM_WIDE_PX)).sum()),
    )


def _score(
    case: Case,
    d: Detections,
    radius: np.ndarray,
    view2: Detections | None,
    view3: Detections | None = None,
    distance: np.ndarray | None = None,
) -> dict:
    """Counts per band and for the outer region (rim counts in the ``"all"`` band)."""
    gi = np.clip(np.rint(case.gt_xy).astype(int), 0, [case.model.width - 1, case.model.height - 1])
    ring_tol = (
        np.maximum(radius[gi[:, 1], gi[:, 0]], 1.0)
        if radius.ndim
        else np.full(len(gi), float(radius))
    )
    out = {}
    res = score_detections(
        d.xy,
        d.bearings,
        case.gt_xy,
        case.gt_incidence,
        tol_px=3.0,
        ring_tol_px=ring_tol,
        region_mask=case.region,
        dont_care_xy=case.dont_care_xy,
    )
    gt_outer = mask_at(case.outer, case.gt_xy)
    det_outer = mask_at(case.outer, d.xy)
    res_outer = score_detections(
        d.xy[det_outer],
        d.bearings[det_outer],
        case.gt_xy[gt_outer],
        case.gt_incidence[gt_outer],
        tol_px=3.0,
        ring_tol_px=ring_tol[gt_outer],
        region_mask=case.region & case.outer,
        dont_care_xy=case.dont_care_xy,
    )
    res["outer"] = res_outer["all"]
    rep: dict = {}
    if view2 is not None:
        rep = _rotation_rep(case, d, view2, case.region)
        rep["outer"] = _rotation_rep(case, d, view2, case.region & case.outer)["all"]
    rept: dict = {}
    if view3 is not None and case.view3 is not None:
        rept = _translation_rep(case, d, view3, case.region)
        rept["outer"] = _translation_rep(case, d, view3, case.region & case.outer)["all"]
    rim, rim_wide = _rim_counts(case, d, distance)
    for band, s in res.items():
        row = {
            "n_true": s.n_true,
            "n_matched": s.n_matched,
            "n_ring": 0 if math.isnan(s.recall_ring) else round(s.recall_ring * s.n_true),
            "n_det": s.n_detections,
            "n_det_ok": 0 if math.isnan(s.precision) else round(s.precision * s.n_detections),
            "err_sum": 0.0 if math.isnan(s.error_mean_px) else s.error_mean_px * s.n_matched,
            "rep_n1": 0,
            "rep_n2": 0,
            "rep_matched": 0,
            "rept_n1": 0,
            "rept_n2": 0,
            "rept_matched": 0,
            "n_images": 1,
            "n_rim": rim if band == "all" else 0,
            "n_rim_wide": rim_wide if band == "all" else 0,
        }
        if band in rep:
            r = rep[band]
            row.update(rep_n1=r.n1, rep_n2=r.n2, rep_matched=r.n_matched)
        if band in rept:
            r = rept[band]
            row.update(rept_n1=r.n1, rept_n2=r.n2, rept_matched=r.n_matched)
        out[band] = row
    return out


def _equal_budget(a: tuple, b: tuple) -> tuple[tuple, tuple]:
    """Cut two detectors' (view 1, view 2, view 3) detections to equal counts, per view."""
    out_a, out_b = [], []
    for da, db in zip(a, b):
        if da is None or db is None:
            out_a.append(da)
            out_b.append(db)
            continue
        k = min(len(da), len(db))
        out_a.append(da.top(k))
        out_b.append(db.top(k))
    return tuple(out_a), tuple(out_b)


def run_suite(
    specs: Sequence[DetectorSpec],
    config: SuiteConfig,
    *,
    progress=None,
    keep_examples: int = 0,
) -> tuple[list[dict], list[tuple[Case, dict[str, Detections]]]]:
    """Evaluate ``specs`` on every case; returns (rows, a few examples for overlays).

    A progress line per case goes to ``progress`` (default: standard error).
    """
    progress = sys.stderr if progress is None else progress
    cases: list[Cases] = []
    if config.synthetic:
        cases.append(
            synthetic_cases(
                quick=config.quick,
                size=config.size,
                scenes=config.scenes,
                lenses=config.lenses,
                borders=config.borders,
                supersample=config.supersample,
            )
        )
    if config.real:
        cases.append(real_cases(quick=config.quick, borders=config.borders))
    rows: list[dict] = []
    examples: list[tuple[Case, dict[str, Detections]]] = []
    built: dict[tuple, Any] = {}
    t0 = time.perf_counter()
    count = 0
    total = sum(len(c) for c in cases)
    calib: dict[int, tuple[Any, np.ndarray]] = {}  # id(model) -> (model, region)
    for stream in cases:
        for case in stream:
            count += 1
            distance = None if case.border_area is None else border_distance(case.border_area)
            regions = _Regions(case, calib)
            for n in config.arcs:
                for t in config.thresholds:
                    scored = case.detectable(t)
                    dets, dets2, dets3, radii = {}, {}, {}, {}
                    for spec in specs:
                        key = (id(case.model), id(case.mask), spec, n, t)
                        if key not in built:
                            built[key] = spec.build(case.model, n=n, threshold=t, mask=case.mask)
                        fn = built[key]
                        m = regions.mask(spec.mask, fn)
                        dets[spec.name] = fn(case.image, m)
                        dets2[spec.name] = fn(case.image2, m) if case.image2 is not None else None
                        dets3[spec.name] = (
                            fn(case.view3.image, m) if case.view3 is not None else None
                        )
                        radii[spec.name] = getattr(fn, "radius_px", np.asarray(3.0))
                    base = specs[0].name
                    meta = {
                        "case": case.name,
                        "lens": case.lens,
                        "lens_class": case.lens_class,
                        "data": "real" if case.source.startswith("real") else "synthetic",
                        "source": case.source,
                        "n": n,
                        "t": t,
                    }
                    views = {name: (dets[name], dets2[name], dets3[name]) for name in dets}
                    for spec in specs:
                        runs = [(spec.name, "all", views[spec.name])]
                        if spec.name != base:
                            # equal budget, pairwise: both cut to the smaller count, per view
                            mine, theirs = _equal_budget(views[spec.name], views[base])
                            runs += [
                                (spec.name, "equal", mine),
                                (base, f"equal:{spec.name}", theirs),
                            ]
                        for name, budget, (d, d2, d3) in runs:
                            counts = _score(scored, d, radii[name], d2, d3, distance)
                            for band, c in counts.items():
                                rows.append(
                                    {**meta, "detector": name, "budget": budget, "band": band, **c}
                                )
                    if len(examples) < keep_examples and n == config.arcs[0]:
                        examples.append((case, dets))
            elapsed = time.perf_counter() - t0
            print(
                f"[eval] {count:3d} of {total} {case.name:40s} {elapsed:6.1f} s, "
                f"{_eta(elapsed, count, total)} left",
                file=progress,
                flush=True,
            )
    return rows, examples


def _eta(elapsed: float, done: int, total: int) -> str:
    """The time left at the mean pace so far, as m:ss (``"0:00"`` when done).

    Example:
        >>> _eta(30.0, 3, 9)
        '1:00'
    """
    left = elapsed / max(done, 1) * max(total - done, 0)
    return f"{int(left // 60)}:{int(left % 60):02d}"


class _Regions:
    """A case's detection masks, computed when first asked for: the calibration's valid
    region (one per camera model, shared) and the automatic one from the case's image."""

    def __init__(self, case: Case, calib: dict[int, tuple[Any, np.ndarray]]) -> None:
        self.case, self.calib = case, calib
        self.regions: dict[str, ValidRegion] = {}
        self.masks: dict[tuple[str, float], np.ndarray] = {}

    def mask(self, kind: str, detector: Any) -> np.ndarray | None:
        """The ``kind`` mask (see :data:`.detectors.MASKS`) kept ``detector``'s ring reach
        from the border."""
        if kind == "none":
            return None
        lut = getattr(detector, "lut", None)
        key = (kind, id(lut) if lut is not None else float(detector.reach_px))
        if key not in self.masks:
            if kind not in self.regions:
                model = self.case.model
                if id(model) not in self.calib:
                    self.calib[id(model)] = (model, calibration_region(model))
                area = self.calib[id(model)][1]
                frames = self.case.image if kind == "auto" else None
                self.regions[kind] = valid_region(model, frames, calibration=area)
            region = self.regions[kind]
            reach = (
                detector.reach_px
                if lut is None
                else ring_reach_px(lut, near=region.border_distance() <= 16.0)
            )
            self.masks[key] = region.for_ring(reach).mask
        return self.masks[key]


def aggregate(rows: list[dict], by: str = "lens_class") -> list[dict]:
    """Sum counts by (data, ``by``, detector, n, t, budget, band) and derive ratios.

    ``by`` is the grouping field (``"lens_class"``, ``"source"`` for one real set, or
    ``"data"`` for everything pooled); the output rows carry it under its own name.
    """
    acc: dict[tuple, dict[str, float]] = defaultdict(lambda: dict.fromkeys(COUNT_KEYS, 0.0))
    for r in rows:
        k = (r["data"], r[by], r["detector"], r["n"], r["t"], r["budget"], r["band"])
        for name in COUNT_KEYS:
            acc[k][name] += r.get(name, 0)
    out = []
    for (data, cls, det, n, t, budget, band), c in sorted(acc.items()):
        out.append(
            {
                "data": data,
                by: cls,
                "detector": det,
                "n": n,
                "t": t,
                "budget": budget,
                "band": band,
                **{k: c[k] for k in COUNT_KEYS},
                "recall3": _div(c["n_matched"], c["n_true"]),
                "recall_ring": _div(c["n_ring"], c["n_true"]),
                "precision": _div(c["n_det_ok"], c["n_det"]),
                "error_px": _div(c["err_sum"], c["n_matched"]),
                "repeatability": _div(c["rep_matched"], min(c["rep_n1"], c["rep_n2"])),
                "repeatability_translation": _div(
                    c["rept_matched"], min(c["rept_n1"], c["rept_n2"])
                ),
                "rim_per_image": _div(c["n_rim"], c["n_images"]),
                "rim_wide_per_image": _div(c["n_rim_wide"], c["n_images"]),
            }
        )
    return out


def _div(a: float, b: float) -> float:
    return float(a) / float(b) if b else float("nan")
