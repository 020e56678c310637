"""Tables, target checks, plots and overlay figures of an evaluation run."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..overlay import draw_keypoints, side_by_side
from .cases import Case
from .detectors import Detections

BAND_ORDER = ("0-30", "30-60", "60-90", ">90", "outer", "all")
BASELINE = "opencv"
#: Precision / repeatability deltas are judged only in bands where both detectors have at
#: least this many detections (precision) or matched-view detections (repeatability):
#: below it one detection moves the ratio by more than the 1-point tolerance.
MIN_SUPPORT = 50


#: The detectors drawn in the band plots (the tables list all of them).
PLOT_STYLE: dict[str, dict[str, Any]] = {
    "opencv": dict(color="black", ls="--", marker="o"),
    "circle": dict(color="tab:orange", marker="s", alpha=0.8),
    "constant": dict(color="tab:green", marker="^", alpha=0.8),
    "lens": dict(color="tab:purple", marker="v", alpha=0.8),
    "planar+shift+merge": dict(color="tab:gray", marker="x"),
    "default": dict(color="tab:red", marker="o", lw=2.5),
}


def _support(a: dict, key: str) -> float:
    return a["n_det"] if key == "precision" else min(a["rep_n1"], a["rep_n2"])


def _f(v: float, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def write_csv(agg: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(agg[0].keys()))
        w.writeheader()
        w.writerows(agg)


def _index(agg: list[dict]) -> dict[tuple, dict]:
    return {
        (a["data"], a["lens_class"], a["detector"], a["n"], a["t"], a["budget"], a["band"]): a
        for a in agg
    }


def groups(agg: list[dict]) -> list[tuple[str, str]]:
    return sorted({(a["data"], a["lens_class"]) for a in agg})


def markdown_tables(agg: list[dict], detectors: list[str]) -> str:
    """One table per (data, lens class, n, t): detectors x metrics, outer region and overall."""
    idx = _index(agg)
    out = []
    for data, cls in groups(agg):
        for n in sorted({a["n"] for a in agg}):
            for t in sorted({a["t"] for a in agg}):
                ref = idx.get((data, cls, BASELINE, n, t, "all", "all"))
                if ref is None:
                    continue
                out.append(
                    f"\n**{cls}, {data}, fast{n}, t={t}** ({int(ref['n_true'])} corners, "
                    f"{int(idx[(data, cls, BASELINE, n, t, 'all', 'outer')]['n_true'])} outer)\n"
                )
                out.append(
                    "| detector | R3 outer | R3 all | Rring all | P outer | P all | rep outer | "
                    "rep all | rep-T all | err px | equal budget vs opencv: R3 outer | P all | "
                    "rep all |"
                )
                out.append("|---" * 13 + "|")
                for d in detectors:
                    a = {b: idx.get((data, cls, d, n, t, "all", b)) for b in ("outer", "all")}
                    e = {b: idx.get((data, cls, d, n, t, "equal", b)) for b in ("outer", "all")}
                    p = {
                        b: idx.get((data, cls, BASELINE, n, t, f"equal:{d}", b))
                        for b in ("outer", "all")
                    }
                    aa, ao = a["all"], a["outer"]
                    if aa is None:
                        continue
                    if ao is None:  # no outer band for this lens: its cells read nan
                        ao = defaultdict(lambda: float("nan"))

                    def pair(key: str, band: str, e=e, p=p) -> str:
                        eb, pb = e[band], p[band]
                        if eb is None or pb is None:
                            return "-"
                        return f"{_f(eb[key])} / {_f(pb[key])}"

                    out.append(
                        f"| {d} | {_f(ao['recall3'])} | {_f(aa['recall3'])} | "
                        f"{_f(aa['recall_ring'])} | {_f(ao['precision'])} | "
                        f"{_f(aa['precision'])} | {_f(ao['repeatability'])} | "
                        f"{_f(aa['repeatability'])} | "
                        f"{_f(aa['repeatability_translation'])} | "
                        f"{_f(aa['error_px'], 2)} | "
                        f"{pair('recall3', 'outer')} | {pair('precision', 'all')} | "
                        f"{pair('repeatability', 'all')} |"
                    )
    return "\n".join(out) + "\n"


def target_check(agg: list[dict], candidate: str = "default") -> tuple[str, bool]:
    """The issue's targets for ``candidate`` vs planar FAST, per lens class; Markdown + all-pass."""
    idx = _index(agg)
    lines = [
        "| lens class | data | n | t | R3 outer planar -> ours | recall target | "
        "worst precision delta (band, budget) | worst repeatability delta | "
        "central / 90-deg lens R3 delta | drops in bands of < 50 items (not judged) | verdict |",
        "|---" * 11 + "|",
    ]
    all_ok = True
    for data, cls in groups(agg):
        for n in sorted({a["n"] for a in agg}):
            for t in sorted({a["t"] for a in agg}):
                base = idx.get((data, cls, BASELINE, n, t, "all", "outer"))
                ours = idx.get((data, cls, candidate, n, t, "all", "outer"))
                if base is None or ours is None:
                    continue
                if not idx[(data, cls, BASELINE, n, t, "all", "all")]["n_true"]:
                    continue  # image sets without corners: scored for their rim only
                need = 0.05 if n < 12 else 0.10
                if base["n_true"]:
                    rb, ro = base["recall3"], ours["recall3"]
                    rec_ok = (ro >= rb + need) or (n < 12 and rb >= 0.95 and ro >= 0.99)
                    rec_txt = f"{_f(rb)} -> {_f(ro)} ({ro - rb:+.3f})"
                else:  # no outer region (a 90-degree lens): "no harm", within 1 point
                    b_all = idx[(data, cls, BASELINE, n, t, "all", "all")]
                    o_all = idx[(data, cls, candidate, n, t, "all", "all")]
                    rb, ro = b_all["recall3"], o_all["recall3"]
                    rec_ok = ro >= rb - 0.01
                    rec_txt = f"no outer band; all: {_f(rb)} -> {_f(ro)} ({ro - rb:+.3f})"
                worst_p, worst_r = (math.inf, ""), (math.inf, "")
                thin: list[str] = []
                for budget in ("all", "equal"):
                    base_budget = budget if budget == "all" else f"equal:{candidate}"
                    for band in BAND_ORDER:
                        b = idx.get((data, cls, BASELINE, n, t, base_budget, band))
                        o = idx.get((data, cls, candidate, n, t, budget, band))
                        if b is None or o is None:
                            continue
                        for key, worst, slot in (
                            ("precision", worst_p, 0),
                            ("repeatability", worst_r, 1),
                        ):
                            if not (b[key] == b[key] and o[key] == o[key]):  # a NaN
                                continue
                            delta = o[key] - b[key]
                            where = f"{band}, {budget}"
                            if _support(b, key) < MIN_SUPPORT or _support(o, key) < MIN_SUPPORT:
                                if delta < -0.01:
                                    n_min = int(min(_support(b, key), _support(o, key)))
                                    thin.append(f"{key[:3]} {delta:+.3f} ({where}, n={n_min})")
                                continue
                            if delta < worst[0]:
                                if slot == 0:
                                    worst_p = (delta, where)
                                else:
                                    worst_r = (delta, where)
                pr_ok = worst_p[0] >= -0.01 or worst_p[0] == math.inf
                rp_ok = worst_r[0] >= -0.01 or worst_r[0] == math.inf
                cb = idx.get((data, cls, BASELINE, n, t, "all", "0-30"))
                co = idx.get((data, cls, candidate, n, t, "all", "0-30"))
                central = "-"
                central_ok = True
                if cb and co and cb["n_true"]:
                    dc = co["recall3"] - cb["recall3"]
                    central = f"{dc:+.3f}"
                    central_ok = dc >= -0.01
                ok = rec_ok and pr_ok and rp_ok and central_ok
                all_ok &= ok
                rep_txt = "-" if worst_r[0] == math.inf else f"{worst_r[0]:+.3f} ({worst_r[1]})"
                pre_txt = "-" if worst_p[0] == math.inf else f"{worst_p[0]:+.3f} ({worst_p[1]})"
                lines.append(
                    f"| {cls} | {data} | {n} | {t} | {rec_txt} | "
                    f"{'met' if rec_ok else 'MISSED'} | {pre_txt} | {rep_txt} | {central} | "
                    f"{'; '.join(thin) or '-'} | {'PASS' if ok else 'FAIL'} |"
                )
    return "\n".join(lines) + "\n", all_ok


def plots(agg: list[dict], detectors: list[str], out_dir: Path) -> list[Path]:
    """Recall and repeatability against incidence band, a PNG per lens class (matplotlib).

    Where a group has no repeatability (no second views: the real checkerboard sets), the
    second panel shows precision, so that no panel is drawn empty.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    idx = _index(agg)
    bands = ("0-30", "30-60", "60-90", ">90")
    paths = []
    for data, cls in groups(agg):
        ns = sorted({a["n"] for a in agg})
        t = sorted({a["t"] for a in agg})[0]
        drawn = [d for d in detectors if d in PLOT_STYLE]

        def curve(key: str, d: str, n: int, data=data, cls=cls, t=t) -> list[float]:
            return [idx.get((data, cls, d, n, t, "all", b), {}).get(key, np.nan) for b in bands]

        # a set without second views (the real checkerboards) has no repeatability:
        # its second panel shows precision instead of an empty frame
        has_rep = any(np.isfinite(curve("repeatability", d, n)).any() for d in drawn for n in ns)
        second = ("repeatability", "repeatability") if has_rep else ("precision", "precision")
        fig, axes = plt.subplots(1, 2 * len(ns), figsize=(5 * 2 * len(ns), 3.6), squeeze=False)
        for j, n in enumerate(ns):
            for k, (key, title) in enumerate((("recall3", "recall @ 3 px"), second)):
                ax = axes[0, 2 * j + k]
                for d in drawn:
                    ax.plot(range(len(bands)), curve(key, d, n), label=d, **PLOT_STYLE[d])
                ax.set_xticks(range(len(bands)), bands)
                ax.set_xlabel("incidence (deg)")
                ax.set_title(f"fast{n} {title}")
                ax.set_ylim(0, 1.02)
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"{cls} ({data}), t={t}")
        fig.tight_layout()
        path = out_dir / f"bands_{data}_{cls.replace('>', 'gt')}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def overlays(
    examples: list[tuple[Case, dict[str, Detections]]],
    out_dir: Path,
    left: str = BASELINE,
    right: str = "default",
) -> list[Path]:
    """Original FAST vs ours over the image: green detections, red ground truth."""
    paths = []
    for case, dets in examples:
        if left not in dets or right not in dets:
            continue
        panels = [
            draw_keypoints(
                case.image, dets[name].xy, truth_xy=case.gt_xy, label=f"{name}: {len(dets[name])}"
            )
            for name in (left, right)
        ]
        path = out_dir / f"overlay_{case.name.replace('/', '_').replace('.jpg', '')}.png"
        cv2.imwrite(str(path), side_by_side(*panels))
        paths.append(path)
    return paths


def _by(agg: list[dict], by: str) -> dict[tuple, dict]:
    return {
        (a["data"], a[by], a["detector"], a["n"], a["t"], a["budget"], a["band"]): a for a in agg
    }


def rim_table(
    agg_class: list[dict],
    agg_source: list[dict],
    *,
    plain: str = "default",
    calibration: str = "default+calibration",
    auto: str = "default+auto",
    no_edge: str = "no-edge+auto",
    n: int = 9,
    t: int = 25,
) -> str:
    """Rim false positives per image, per lens class (synthetic) and per real set, with
    the recall of the masked detector against the unmasked one, and the masked detector
    without its edge-response test (``no_edge``; "-" where it did not run) (Markdown).

    ``agg_class`` comes from ``aggregate(rows)``, ``agg_source`` from
    ``aggregate(rows, by="source")``.
    """
    head = (
        "| lens class / set | data | images | rim FP/img planar FAST | ours: no mask | "
        "calibration mask | auto mask | within 10 px: planar / no mask / auto | "
        "R3 all: no mask -> auto | R3 outer: no mask -> auto | "
        "P at equal budget: ours + auto / planar FAST | "
        "without the edge test: rim FP/img, P at equal budget (ours / planar) |"
    )
    lines = [head, "|---" * 12 + "|"]
    for agg, by in ((agg_class, "lens_class"), (agg_source, "source")):
        idx = _by(agg, by)
        groups_ = sorted(
            {(a["data"], a[by]) for a in agg if by == "lens_class" or a["data"] == "real"}
        )
        for data, group in groups_:
            if by == "lens_class" and data == "real":
                continue  # real sets are listed one by one
            found = {
                d: idx.get((data, group, d, n, t, "all", "all"))
                for d in (BASELINE, plain, calibration, auto)
            }
            cell = {d: v for d, v in found.items() if v is not None}
            if len(cell) < len(found):
                continue
            out_p = idx.get((data, group, plain, n, t, "all", "outer"))
            out_a = idx.get((data, group, auto, n, t, "all", "outer"))

            def rec(p: dict | None, a: dict | None) -> str:
                if p is None or a is None or not p["n_true"]:
                    return "-"
                return (
                    f"{_f(p['recall3'])} -> {_f(a['recall3'])} ({a['recall3'] - p['recall3']:+.3f})"
                )

            e = idx.get((data, group, auto, n, t, "equal", "all"))
            b = idx.get((data, group, BASELINE, n, t, f"equal:{auto}", "all"))
            eq = (
                "-"
                if e is None or b is None or not e["n_det"]
                else (f"{_f(e['precision'])} / {_f(b['precision'])}")
            )
            ne = idx.get((data, group, no_edge, n, t, "all", "all"))
            ne_e = idx.get((data, group, no_edge, n, t, "equal", "all"))
            ne_b = idx.get((data, group, BASELINE, n, t, f"equal:{no_edge}", "all"))
            no_edge_cell = (
                "-"
                if ne is None
                else f"{_f(ne['rim_per_image'], 2)}, "
                + (
                    "-"
                    if ne_e is None or ne_b is None or not ne_e["n_det"]
                    else f"{_f(ne_e['precision'])} / {_f(ne_b['precision'])}"
                )
            )
            name = group.removeprefix("real-")
            lines.append(
                f"| {name} | {data} | {int(cell[plain]['n_images'])} | "
                f"{_f(cell[BASELINE]['rim_per_image'], 2)} | "
                f"{_f(cell[plain]['rim_per_image'], 2)} | "
                f"{_f(cell[calibration]['rim_per_image'], 2)} | "
                f"{_f(cell[auto]['rim_per_image'], 2)} | "
                f"{_f(cell[BASELINE]['rim_wide_per_image'], 1)} / "
                f"{_f(cell[plain]['rim_wide_per_image'], 1)} / "
                f"{_f(cell[auto]['rim_wide_per_image'], 1)} | "
                f"{rec(cell[plain], cell[auto])} | {rec(out_p, out_a)} | {eq} | "
                f"{no_edge_cell} |"
            )
    return "\n".join(lines) + "\n"


def ablation_table(agg_data: list[dict], detectors: list[str], *, n: int = 9, t: int = 25) -> str:
    """Each detector's figures with all lens classes pooled, per data kind (Markdown);
    ``agg_data`` from ``aggregate(rows, by="data")``."""
    idx = _by(agg_data, "data")
    out = []
    for data in sorted({a["data"] for a in agg_data}):
        out.append(f"\n**{data}, all lens classes pooled, fast{n}, t={t}**\n")
        out.append(
            "| detector | R3 outer | R3 all | P all | equal budget vs planar FAST: P all "
            "(ours / planar) | rep all | err px | rim FP/img |"
        )
        out.append("|---" * 8 + "|")
        for d in detectors:
            a = idx.get((data, data, d, n, t, "all", "all"))
            o = idx.get((data, data, d, n, t, "all", "outer"))
            if a is None:
                continue
            e = idx.get((data, data, d, n, t, "equal", "all"))
            p = idx.get((data, data, BASELINE, n, t, f"equal:{d}", "all"))
            eq = "-" if e is None or p is None else f"{_f(e['precision'])} / {_f(p['precision'])}"
            out.append(
                f"| {d} | {_f(o['recall3']) if o else '-'} | {_f(a['recall3'])} | "
                f"{_f(a['precision'])} | {eq} | {_f(a['repeatability'])} | "
                f"{_f(a['error_px'], 2)} | {_f(a['rim_per_image'], 2)} |"
            )
    return "\n".join(out) + "\n"
