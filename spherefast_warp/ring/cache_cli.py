"""``spherefast cache info|clear``: what the LUT disk cache holds, and emptying it.

An entry of :data:`spherefast_warp.cli.COMMANDS`; nothing in the ring package imports
this module.
"""

from __future__ import annotations

import argparse

from .cache import CacheInfo, cache_clear, cache_info


def format_size(n_bytes: float) -> str:
    """A size for people: ``"512 B"``, ``"12.3 MB"`` (SI units, as the cap's MB).

    Example:
        >>> format_size(12_345_678)
        '12.3 MB'
    """
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= 0.99995 * scale:  # 999.96 kB reads "1.0 MB", not "1000.0 kB"
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{int(n_bytes)} B"


def _describe(info: CacheInfo) -> str:
    if info.folder is None:
        return "LUT cache: off (SPHEREFAST_CACHE_DIR)"
    return (
        f"LUT cache: {info.folder}\n"
        f"entries:   {info.entries}\n"
        f"size:      {format_size(info.bytes)} of {format_size(info.cap_bytes)}"
        " (cap: SPHEREFAST_CACHE_MAX_MB)"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    actions = p.add_subparsers(dest="cache_action", required=True)
    for name, text in (("info", "folder, entries, size and cap"), ("clear", "remove every entry")):
        q = actions.add_parser(name, help=text)
        q.add_argument("--dir", default=None, help="cache folder (default: SPHEREFAST_CACHE_DIR)")


def run(a: argparse.Namespace) -> int:
    if a.cache_action == "info":
        print(_describe(cache_info(a.dir)))
        return 0
    removed = cache_clear(a.dir)
    if removed.folder is None:
        print(_describe(removed))
        return 0
    entries = f"{removed.entries} {'entry' if removed.entries == 1 else 'entries'}"
    print(f"removed {entries} ({format_size(removed.bytes)}) from {removed.folder}")
    return 0
