"""The frame's host copies, counted and timed (part of ``spherefast-service bench``).

Each path a frame takes to the detector, with the copies it makes now and made before
(commit 086dbef), and the time of each step on this machine at the given sizes:

* **request over Zenoh**: client ``encode_raw_frame`` and ``ZBytes(payload)``; service
  ``ZBytes.to_bytes()`` (zenoh-python 1.10 exports no buffer, shared memory included),
  ``decode_frame`` (a view), the detector's copy into its pinned staging buffer (CUDA;
  the CPU kernels read the view in place);
* **MCAP record** (protobuf ``foxglove.RawImage``): ``decode_image_message`` views the
  record's bytes, then the staging copy;
* **NumPy array** (``SphereFast.detect``): the staging copy only.

"Before" is timed with the same calls the old code made: a copy of the message out of its
16-byte envelope (the private ``SFFR`` envelope is gone since: a frame is the message
itself), the protobuf runtime's parse (which copies ``data``), and an encoder that went
through ``tobytes()``, the message field, ``SerializeToString()`` and the envelope.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

#: path -> step -> (copies now, copies before); a staging copy happens on CUDA only.
COPIES: dict[str, dict[str, tuple[int, int]]] = {
    "request over Zenoh, client": {"encode_raw_frame": (1, 4), "ZBytes(payload)": (1, 1)},
    "request over Zenoh, service": {
        "ZBytes.to_bytes()": (1, 1),
        "envelope split": (0, 1),
        "protobuf data field": (0, 1),
        "pinned staging (CUDA)": (1, 1),
    },
    "MCAP protobuf record": {"protobuf data field": (0, 1), "pinned staging (CUDA)": (1, 1)},
    "NumPy array": {"pinned staging (CUDA)": (1, 1)},
}


def _median_us(fn: Callable[[], Any], reps: int) -> float:
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e6)


def _old_encode(image: np.ndarray) -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    h, w = image.shape
    msg = RawImage(width=w, height=h, encoding="mono8", step=w)
    msg.data = image.tobytes()
    msg.timestamp.FromNanoseconds(1)
    return b"".join((bytes(16), msg.SerializeToString()))  # the old 16-byte envelope


def _staging(shape: tuple[int, int], device: str | None) -> tuple[np.ndarray, str]:
    """A host buffer like the detector's staging one: pinned on CUDA, else pageable."""
    if device and device.startswith("cuda"):
        try:
            import warp as wp

            from spherefast_warp.device import init_warp

            init_warp()
            return wp.empty(shape, dtype=wp.uint8, device="cpu", pinned=True).numpy(), "pinned"
        except Exception as exc:  # no driver: time a pageable copy, and say so
            return np.empty(shape, np.uint8), f"pageable ({type(exc).__name__})"
    return np.empty(shape, np.uint8), "pageable (the CPU detector makes no staging copy)"


def measure(sizes_hw: list[tuple[int, int]], device: str | None, reps: int = 30) -> dict:
    """Time every step of :data:`COPIES` at each size; returns a JSON-ready dict."""
    out: dict[str, Any] = {"copies": {k: dict(v) for k, v in COPIES.items()}, "sizes": {}}
    for h, w in sizes_hw:
        n = max(3, reps if h * w <= 1 << 20 else reps // 3)
        out["sizes"][f"{w}x{h}"] = _measure_size((h, w), device, n)
    return out


def _measure_size(size_hw: tuple[int, int], device: str | None, n: int) -> dict[str, Any]:
    import zenoh
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from .bench import noise_frame
    from .codec import decode_frame, encode_raw_frame

    image = noise_frame(size_hw, 0)
    payload = encode_raw_frame(image)
    zbytes = zenoh.ZBytes(payload)
    enveloped = bytes(16) + payload  # what the old decoder had to split
    staging, kind = _staging(size_hw, device)
    frame = decode_frame(payload)
    steps = {
        "encode_raw_frame": _median_us(lambda: encode_raw_frame(image), n),
        "encode before (4 copies)": _median_us(lambda: _old_encode(image), n),
        "ZBytes(payload)": _median_us(lambda: zenoh.ZBytes(payload), n),
        "ZBytes.to_bytes()": _median_us(zbytes.to_bytes, n),
        "envelope before: bytes(payload[16:])": _median_us(lambda: bytes(enveloped[16:]), n),
        "protobuf parse + .data before": _median_us(lambda: RawImage.FromString(payload).data, n),
        "decode_frame (views)": _median_us(lambda: decode_frame(payload), n),
        "decode before (envelope + parse)": _median_us(
            lambda: RawImage.FromString(bytes(enveloped[16:])).data, n
        ),
        "staging copy": _median_us(lambda: np.copyto(staging, frame.image), n),
    }
    return {
        "bytes": len(payload),
        "reps": n,
        "median_us": steps,
        "staging": kind,
        "decoded_frame_is_a_view": bool(
            np.shares_memory(frame.image, np.frombuffer(payload, np.uint8))
        ),
    }


def print_table(result: dict) -> None:
    """The copies per path, then the timed steps per size."""
    print("frame path, host copies now (before): ", end="")
    print(
        "; ".join(
            f"{path}: {sum(c for c, _ in steps.values())} ({sum(b for _, b in steps.values())})"
            for path, steps in result["copies"].items()
        )
    )
    sizes = list(result["sizes"])
    print(f"  {'step (median us)':<40}" + "".join(f"{s:>12}" for s in sizes))
    for step in result["sizes"][sizes[0]]["median_us"]:
        row = "".join(f"{result['sizes'][s]['median_us'][step]:12.1f}" for s in sizes)
        print(f"  {step:<40}{row}")
    first = result["sizes"][sizes[0]]
    view = "a view of the payload" if first["decoded_frame_is_a_view"] else "a COPY"
    print(f"  staging: {first['staging']}; decode_frame gives {view}")
