"""Service latency and throughput against in-process detect (same as ``spherefast-service bench``).

Usage: ``python benchmarks/bench_service.py [--sizes 640x480,1440x1440] [--clients 1,4,8]``
"""

from __future__ import annotations

import sys

from spherefast_service.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
