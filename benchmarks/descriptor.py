"""Sphere descriptors for 1,000 keypoints against OpenCV's ORB ``compute`` on the same ones.

    python benchmarks/descriptor.py                        # CPU
    python benchmarks/descriptor.py --device cuda:0 --json out.json

A 640x480 textured room through a 190-degree lens (the matching evaluation's scene,
:func:`spherefast_warp.evaluation.matching.textured_room`) gives the keypoints:
``SphereFast.detect`` with ``max_keypoints`` = 1000. Timed, interleaved round by round so
that a loaded machine slows all alike (medians):

* ``sphere``: :meth:`SphereDescriptor.compute` from a host image and host bearings to host
  descriptors (integral image, uploads and downloads included);
* ``sphere kernels``: :meth:`SphereDescriptor.launch` on arrays already on the device
  (integral image included; on CUDA with a synchronize after it);
* ``orb``: ``cv2.ORB_create().compute(image, keypoints)`` on the same keypoints with their
  angles given (ORB measures no orientation in ``compute``; ours does).

The ratio sphere / ORB is printed (issue 19's targets: <= 2 on the CPU; <= 50 us for the
kernels on an H100). Speed is never asserted in tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spherefast_warp import EquidistantModel, SphereFast  # noqa: E402
from spherefast_warp.bench import race  # noqa: E402
from spherefast_warp.descriptor import SphereDescriptor  # noqa: E402
from spherefast_warp.evaluation.matching import textured_room  # noqa: E402
from spherefast_warp.evaluation.render import render  # noqa: E402

TARGET_CPU_RATIO = 2.0
TARGET_GPU_US = 50.0
KEYPOINTS = 1000


def stage_times(d: SphereDescriptor, img: Any, b: Any, r: Any, rounds: int) -> dict[str, float]:
    """Median GPU time of each kernel of :meth:`SphereDescriptor.launch` (CUDA events)."""
    from spherefast_warp.kernels import descriptor as kd

    names = {
        kd.integral_rows.key: "integral rows",
        kd.integral_col_blocks.key: "integral col blocks",
        kd.integral_col_carry.key: "integral col carry",
        kd.integral_col_add.key: "integral col add",
        d._patch.key: "patch frames",
        kd.orient_kernel.key: "orientation",
        kd.bits_kernel.key: "bits",
    }
    times: dict[str, list[float]] = {v: [] for v in names.values()}
    launch = wp.launch

    stream = wp.get_stream(d.device)

    def timed(kernel: Any, *args: Any, **kw: Any) -> None:
        start = wp.Event(device=d.device, enable_timing=True)
        end = wp.Event(device=d.device, enable_timing=True)
        stream.record_event(start)
        launch(kernel, *args, **kw)
        stream.record_event(end)
        wp.synchronize_event(end)
        times[names[kernel.key]].append(wp.get_event_elapsed_time(start, end) * 1e-3)

    wp.launch = timed  # the descriptor module calls wp.launch through the warp module
    try:
        for _ in range(rounds):
            d.launch(img, b, r)
    finally:
        wp.launch = launch
    return {k: float(np.median(v)) for k, v in times.items() if v}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda:0")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--inner", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    a = p.parse_args(argv)
    model = EquidistantModel.from_fov(190.0, (480, 640))
    image = render(model, textured_room(), supersample=2, blur_sigma=0.5, noise_sigma=2.0).image
    det = SphereFast(model, device=a.device)
    kps = det.detect(image, threshold=8, max_keypoints=KEYPOINTS)
    d = SphereDescriptor(model, rc=det.lut.rc, device=a.device, threads=a.threads)
    bearings = np.ascontiguousarray(kps.bearings)
    out = d.compute(image, bearings)
    cv_kps = kps.to_cv2(31.0, angles=np.where(out.keep, out.image_angles, 0.0))
    orb = cv2.ORB_create()
    dev = d.device
    img_d = wp.array(image, dtype=wp.uint8, device=dev)
    b_d = wp.array(bearings, dtype=wp.vec3, device=dev)
    r_d = wp.array(d.radii(None, len(kps)), dtype=wp.float64, device=dev)

    def kernels() -> None:
        d.launch(img_d, b_d, r_d)
        wp.synchronize_device(dev)

    fns: dict[str, Callable[[], Any]] = {
        "sphere": lambda: d.compute(image, bearings),
        "sphere kernels": kernels,
        "orb": lambda: orb.compute(image, cv_kps),
    }
    stages: dict[str, float] = {}
    if dev != "cpu":
        # the kernels alone: one CUDA graph of the whole sequence, replayed (no Python)
        with wp.ScopedCapture(device=dev) as capture:
            d.launch(img_d, b_d, r_d)

        def graph() -> None:
            wp.capture_launch(capture.graph)
            wp.synchronize_device(dev)

        fns["sphere graph"] = graph
        stages = stage_times(d, img_d, b_d, r_d, a.rounds)
    res = race(fns, a.rounds, a.inner)
    kept_orb = len(orb.compute(image, cv_kps)[0])
    ratio = res["sphere"][0] / res["orb"][0]
    ratio_cpu = res["sphere"][1] / res["orb"][1]
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    if dev != "cpu":
        machine += f", {wp.get_device(dev).name}"
    print(f"{len(kps)} keypoints (sphere kept {int(out.keep.sum())}, ORB kept {kept_orb}); {dev}")
    print(f"  {'':<15} {'wall us':>10} {'CPU us':>10}")
    for k, (wall, cpu) in res.items():
        print(f"  {k:<15} {wall * 1e6:10.1f} {cpu * 1e6:10.1f}")
    print(
        f"  ratio sphere / ORB compute: {ratio:.2f} wall, {ratio_cpu:.2f} CPU time "
        f"(target <= {TARGET_CPU_RATIO:g} on the CPU; CPU time adds up all threads)"
    )
    for k, v in stages.items():
        print(f"  stage {k:<20} {v * 1e6:8.1f} us (GPU time, CUDA events)")
    if dev != "cpu":
        us = res["sphere graph"][0] * 1e6
        met = us <= TARGET_GPU_US
        print(
            f"  kernels {us:.1f} us (target <= {TARGET_GPU_US:g} us): {'met' if met else 'missed'}"
        )
    print(f"  machine: {machine}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "device": dev,
                    "machine": machine,
                    "keypoints": len(kps),
                    "kept_sphere": int(out.keep.sum()),
                    "kept_orb": kept_orb,
                    "seconds_wall_cpu": res,
                    "ratio_sphere_over_orb": ratio,
                    "ratio_sphere_over_orb_cpu_time": ratio_cpu,
                    "threads": a.threads,
                    "stages_gpu_s": stages,
                },
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
