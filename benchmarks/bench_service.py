"""The service against in-process detect on one machine (same as ``spherefast-service bench``).

Router + ``serve`` + client processes over loopback, the stream path, and issue 13's
targets with their measured figures (docs/performance.md, "Service latency and throughput").

Usage: ``python benchmarks/bench_service.py [--device cuda:0] [--sizes 640x480,2048x2048]
[--clients 1,4,8] [--quick] [--json FILE]``
"""

from __future__ import annotations

import sys

from spherefast_service.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
