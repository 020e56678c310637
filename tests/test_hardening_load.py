"""A scaled-down load test (the full 8 x 500 + 60 fps run is ``benchmarks/load_test.py``).

The service runs as a subprocess so its resident memory can be sampled; the assertions are
on counts, never on speed: every request answered, exactly the planted error replies,
every stream frame accounted for, and no memory growth proportional to the requests.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("load_test", REPO / "benchmarks" / "load_test.py")
load_test = sys.modules.get("load_test") or importlib.util.module_from_spec(_spec)
if "load_test" not in sys.modules:
    sys.modules["load_test"] = load_test
    _spec.loader.exec_module(load_test)

#: A leak of one raw 320x240 frame per request would be 77 KB a request.
FRAME_BYTES = 320 * 240


@pytest.mark.slow
def test_load_all_answered_no_leak_drops_counted(tmp_path):
    report = load_test.run_load(
        clients=4,
        requests=100,
        fps=30.0,
        bad_every=20,
        timeout=20.0,
        deadline_s=120.0,
        workdir=tmp_path,
    )
    print("\n".join(report.lines()))
    assert report.sent == 400 and report.answered == report.sent
    assert report.wrong_results == 0 and report.ok == 400 - 40
    assert report.errors_by_code == report.expected_errors == {"bad_frame": 20, "size_mismatch": 20}
    s = report.stream
    assert s["published"] > 0 and s["published"] == s["received"] + s["lost_in_transport"]
    assert s["delivered"] == s["received"] - s["dropped_by_service"]
    # Flat memory: after the first 10 % of requests (sessions and buffer pools set up) the
    # service grows by less than a quarter of a frame (or of a reply) per request, plus one
    # allowance for one step of growth: on a loaded 2-core machine 1 run in 5 shows a single
    # +33 MB step (with the code before and after the native CPU kernels; allocator or
    # transport buffers, not pinned down) while the slope stays flat. A leak shows in the
    # slope over the second half, which has no allowance.
    assert report.rss_mb["growth"] * 2**20 < 0.25 * FRAME_BYTES * report.answered + 48 * 2**20
    assert report.rss_slope_bytes_per_request < 0.25 * FRAME_BYTES
