"""The one owner of every detector option: :class:`DetectorConfig`.

Defaults, validation, ``"auto"`` resolution, the command-line flags, the TOML keys, the
per-request overrides on the wire and the settings written into MCAP files all come from
the field table :data:`OPTIONS` here. A default written anywhere else is a bug.

The options fall in two halves:

* the **build** half (:data:`BUILD_KEYS`: ring, rc, k, layout) decides the sampling-ring
  table; together with the detection mask it is the only input of the LUT build and its
  cache key (:meth:`DetectorConfig.ring_spec`);
* the **per-frame** half (:data:`FRAME_KEYS`: threshold, n, nonmax, apex_shift, merge,
  edge, max_keypoints, spread, spread_cells) may change on every call
  (``detect(image, threshold=30)``, ``config.replace(n=12)``); it reaches the kernels as
  device scalars, never as keys of compiled or captured objects.

``ring="auto"`` depends on ``n`` (a per-frame option): the lens-shaped ring of fixed size
for n < 12, a wider interpolated circle for n >= 12 (docs/evaluation.md). A detector built
with ``ring="auto"`` therefore prepares both rings at start, and a per-call ``n`` picks the
ring that ``ring="auto"`` gives for that ``n``, exactly as a new detector would.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .errors import ParameterError
from .ring import LAYOUT_NAMES, RING_MODES

#: ``ring="auto"``: (ring, rc) for n < 12 and for n >= 12. fast9 gains most from the
#: lens-shaped ring of fixed size; fast12 from a wider interpolated circle (it fires on
#: the acute corners that the lens's distortion makes, which the sphere ring undoes).
AUTO_RINGS = {"short": ("shape", 3.0), "long": ("circle", 3.75)}
#: Ring radius at the optical axis when neither the user nor "auto" sets one, pixels.
DEFAULT_RC = 3.0
#: Apex shift (fraction of the ring offset) of every ring but "planar".
DEFAULT_APEX_SHIFT = 0.7
#: Merge radius in ring radii (rc) of every ring but "planar".
DEFAULT_MERGE = 1.3
#: Edge-response rejection of every ring but "planar": the smallest eigenvalue ratio
#: (small / large) of the gradient tensor on the ring's patch of the sphere that a corner
#: keeps (:mod:`spherefast_warp.kernels.edge`). 0.05 is an ideal corner of 155 degrees
#: (``tan(12.5 deg)^2``, FAST-9 itself takes up to 157.5), and above what blurred curved
#: edges of 6 px radius or more give; on the evaluation's scenes it drops only false
#: detections (docs/evaluation.md, "Edge-response rejection"). Not tuned further.
DEFAULT_EDGE = 0.05


def auto_ring(n: int) -> tuple[str, float]:
    """The (ring, rc) that ``ring="auto"`` picks for arc length ``n``."""
    return AUTO_RINGS["short" if n < 12 else "long"]


@dataclass(frozen=True)
class Option:
    """One detector option: its type, range, default and help, in one place."""

    name: str
    kind: type
    default: Any
    help: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    nullable: bool = False  # None means "the ring's own value" (resolved per ring)

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def check(self, value: Any, where: str = "") -> Any:
        """``value`` converted to this option's type, or :class:`ParameterError`."""
        label = f"{where}{self.name}"
        if value is None:
            if self.nullable:
                return None
            raise ParameterError(f"{label} must be set, got None")
        if self.kind is bool:
            if not isinstance(value, bool):
                raise ParameterError(f"{label} must be true or false, got {value!r}")
            return value
        if self.kind is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise ParameterError(
                    f"{label} must be one of {', '.join(self.choices or ())}, got {value!r}"
                )
            return value
        numeric = (int,) if self.kind is int else (int, float)
        import numpy as np  # numpy scalars count as numbers

        if isinstance(value, bool) or not isinstance(value, (*numeric, np.integer, np.floating)):
            raise ParameterError(f"{label} must be {_kind_name(self.kind)}, got {value!r}")
        if self.kind is int and isinstance(value, np.floating):
            raise ParameterError(f"{label} must be an integer, got {value!r}")
        number = self.kind(value)
        if not math.isfinite(number) or not (self.lo <= number <= self.hi):  # type: ignore[operator]
            raise ParameterError(
                f"{label} must be in {_fmt(self.lo)}..{_fmt(self.hi)}, got {value!r}"
            )
        return number

    def parse(self, text: str, where: str = "") -> Any:
        """A string (a command-line flag, a selector parameter) as this option's value."""
        label = f"{where}{self.name}"
        if self.nullable and text.strip().lower() in ("", "none", "auto"):
            return None
        try:
            if self.kind is bool:
                lowered = text.strip().lower()
                if lowered not in ("true", "false", "1", "0", "on", "off", "yes", "no"):
                    raise ValueError(text)
                return self.check(lowered in ("true", "1", "on", "yes"), where)
            if self.kind is str:
                return self.check(text, where)
            return self.check(self.kind(text), where)
        except ValueError as exc:
            if isinstance(exc, ParameterError):
                raise
            raise ParameterError(f"{label} must be {_kind_name(self.kind)}, got {text!r}") from None


def _kind_name(kind: type) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}[kind]


def _fmt(x: float | None) -> str:
    return "?" if x is None else (f"{x:g}" if isinstance(x, float) else str(x))


#: Every detector option, in flag order. The build half first.
OPTIONS: dict[str, Option] = {
    o.name: o
    for o in (
        Option(
            "ring",
            str,
            "auto",
            "sampling ring: auto (shape for n < 12, circle r3.75 for "
            "n >= 12), planar (OpenCV's circle), circle, constant, linear, lens, shape",
            choices=("auto", *RING_MODES),
        ),
        Option(
            "rc",
            float,
            None,
            "ring radius at the optical axis, px (default: the ring's own: 3, or auto's choice)",
            lo=1.0,
            hi=32.0,
            nullable=True,
        ),
        Option(
            "k",
            float,
            None,
            "ring growth of linear / lens (default: the ring's own)",
            lo=0.0,
            hi=1e6,
            nullable=True,
        ),
        Option(
            "layout",
            str,
            "auto",
            "LUT layout: auto, uniform, affine, radial, exact",
            choices=LAYOUT_NAMES,
        ),
        Option("threshold", int, 20, "FAST intensity threshold t", lo=1, hi=254),
        Option("n", int, 9, "contiguous arc length (fast9 .. fast16)", lo=9, hi=16),
        Option("nonmax", bool, True, "3x3 non-maximum suppression on the score"),
        Option(
            "apex_shift",
            float,
            None,
            "move each corner towards the middle of its arc by "
            "this fraction of the ring offset (default: 0 for planar, else 0.7)",
            lo=0.0,
            hi=1.5,
            nullable=True,
        ),
        Option(
            "merge",
            float,
            None,
            "merge detections closer than this many ring radii "
            "(default: 0 for planar, else 1.3; 0 = off)",
            lo=0.0,
            hi=4.0,
            nullable=True,
        ),
        Option(
            "edge",
            float,
            None,
            "reject edge responses: drop a corner whose gradient tensor on its ring's "
            "patch of the sphere has an eigenvalue ratio (small / large) below this "
            f"(default: 0 = off for planar, else {DEFAULT_EDGE}; 0 = off)",
            lo=0.0,
            hi=1.0,
            nullable=True,
        ),
        Option(
            "max_keypoints",
            int,
            20000,
            "keep at most this many, best score first",
            lo=1,
            hi=10_000_000,
        ),
        Option(
            "spread",
            str,
            "top",
            "how max_keypoints picks: top (best score first), grid (best per pixel cell), "
            "sphere (best per cell of equal solid angle on the unit sphere)",
            choices=("top", "grid", "sphere"),
        ),
        Option(
            "spread_cells",
            int,
            0,
            "number of cells for spread grid / sphere (0: auto from max_keypoints)",
            lo=0,
            hi=1_000_000,
        ),
    )
}
#: Options that decide the ring table (a change needs a new LUT, hence a new detector).
BUILD_KEYS = ("ring", "rc", "k", "layout")
#: Options that may change on every call.
FRAME_KEYS = (
    "threshold",
    "n",
    "nonmax",
    "apex_shift",
    "merge",
    "edge",
    "max_keypoints",
    "spread",
    "spread_cells",
)


@dataclass(frozen=True)
class RingSpec:
    """The resolved build half: everything the LUT build depends on besides the model
    and the mask (no ``"auto"``, no None)."""

    ring: str
    rc: float
    k: float | None
    layout: str


@dataclass(frozen=True)
class DetectorConfig:
    """Every option of :class:`~spherefast_warp.SphereFast`, validated on construction.

    None in ``rc``, ``k``, ``apex_shift``, ``merge`` and ``edge`` means the ring's own default,
    resolved by :meth:`resolved` (``"auto"`` likewise). The values given are kept, so
    ``replace(n=12)`` on ``ring="auto"`` re-resolves the ring for the new ``n``.

    Attributes: see :data:`OPTIONS` (``spherefast --help`` prints the same text).

    Raises:
        ParameterError: an option of the wrong type or out of range.

    Example:
        >>> from spherefast_warp import DetectorConfig
        >>> cfg = DetectorConfig(threshold=25)
        >>> cfg.resolved().ring, cfg.replace(n=12).resolved().ring
        ('shape', 'circle')
    """

    ring: str = OPTIONS["ring"].default
    rc: float | None = OPTIONS["rc"].default
    k: float | None = OPTIONS["k"].default
    layout: str = OPTIONS["layout"].default
    threshold: int = OPTIONS["threshold"].default
    n: int = OPTIONS["n"].default
    nonmax: bool = OPTIONS["nonmax"].default
    apex_shift: float | None = OPTIONS["apex_shift"].default
    merge: float | None = OPTIONS["merge"].default
    edge: float | None = OPTIONS["edge"].default
    max_keypoints: int = OPTIONS["max_keypoints"].default
    spread: str = OPTIONS["spread"].default
    spread_cells: int = OPTIONS["spread_cells"].default

    def __post_init__(self) -> None:
        for name, opt in OPTIONS.items():
            object.__setattr__(self, name, opt.check(getattr(self, name)))

    # -- overriding and resolving ----------------------------------------------------

    def replace(self, **changes: Any) -> DetectorConfig:
        """A copy with ``changes`` applied (validated; unknown names are an error)."""
        _check_names(changes, OPTIONS, "detector option")
        return dataclasses.replace(self, **changes)

    def with_frame(self, **changes: Any) -> DetectorConfig:
        """:meth:`replace` restricted to the per-frame half (what a call may change).

        Raises:
            ParameterError: a build option (it would need a new ring table).
        """
        build = sorted(set(changes) & set(BUILD_KEYS))
        if build:
            raise ParameterError(
                f"{', '.join(build)} cannot change per call (they decide the ring table); "
                f"per-call options: {', '.join(FRAME_KEYS)}"
            )
        return self.replace(**changes)

    def resolved(self) -> DetectorConfig:
        """The same configuration with ``"auto"`` and every None resolved."""
        ring, rc = self.ring, self.rc
        if ring == "auto":
            ring, rc_auto = auto_ring(self.n)
            rc = rc_auto if rc is None else rc
        rc = DEFAULT_RC if rc is None else rc
        planar = ring == "planar"
        apex = (
            (0.0 if planar else DEFAULT_APEX_SHIFT) if self.apex_shift is None else self.apex_shift
        )
        merge = (0.0 if planar else DEFAULT_MERGE) if self.merge is None else self.merge
        edge = (0.0 if planar else DEFAULT_EDGE) if self.edge is None else self.edge
        k = RING_MODES[ring].default_k if self.k is None else self.k
        return dataclasses.replace(
            self, ring=ring, rc=rc, k=k, apex_shift=apex, merge=merge, edge=edge
        )

    def ring_spec(self) -> RingSpec:
        """The build half, resolved for this ``n``: the LUT's inputs besides model and mask."""
        r = self.resolved()
        return RingSpec(r.ring, float(r.rc), r.k, r.layout)  # type: ignore[arg-type]

    def ring_specs(self) -> tuple[RingSpec, ...]:
        """Every ring a per-call ``n`` can select (two for ``ring="auto"``, else one)."""
        specs: list[RingSpec] = []
        for n in range(int(OPTIONS["n"].lo or 9), int(OPTIONS["n"].hi or 16) + 1):
            spec = self.replace(n=n).ring_spec()
            if spec not in specs:
                specs.append(spec)
        return tuple(specs)

    @property
    def merge_radius_px(self) -> float:
        """Merge radius in pixels (merge x rc of the resolved ring)."""
        r = self.resolved()
        return float(r.merge) * float(r.rc)  # type: ignore[arg-type]

    # -- the one binding: dicts, TOML tables, selector parameters, argparse -----------

    def to_dict(self) -> dict[str, Any]:
        """Every option as a JSON-serialisable dict (unresolved values as given)."""
        return {name: getattr(self, name) for name in OPTIONS}

    @classmethod
    def from_mapping(
        cls, values: Mapping[str, Any], *, base: DetectorConfig | None = None, where: str = ""
    ) -> DetectorConfig:
        """``base`` (default: the defaults) with ``values`` applied; the inverse of
        :meth:`to_dict`. Strings are parsed (selector parameters, environment); None
        values of non-nullable options are ignored.

        Raises:
            ParameterError: an unknown key, a wrong type or a value out of range; the
                message starts with ``where``.
        """
        _check_names(values, OPTIONS, f"{where}detector option")
        changes: dict[str, Any] = {}
        for name, value in values.items():
            opt = OPTIONS[name]
            if value is None and not opt.nullable:
                continue
            if isinstance(value, str) and opt.kind is not str:
                changes[name] = opt.parse(value, where)
            else:
                changes[name] = opt.check(value, where)
        return dataclasses.replace(base or cls(), **changes)

    @staticmethod
    def frame_overrides(params: Mapping[str, str], where: str = "") -> dict[str, Any]:
        """Per-call overrides from text parameters (a Zenoh selector's ``threshold=25``).

        Raises:
            ParameterError: an unknown or build option, or a bad value.
        """
        build = sorted(set(params) & set(BUILD_KEYS))
        if build:
            raise ParameterError(
                f"{where}{', '.join(build)} cannot change per call (they decide the ring "
                f"table); per-call options: {', '.join(FRAME_KEYS)}"
            )
        _check_names(params, {k: OPTIONS[k] for k in FRAME_KEYS}, f"{where}per-call option")
        return {k: OPTIONS[k].parse(v, where) for k, v in params.items()}

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser | Any, *, title: str = "detector") -> None:
        """Add one flag per option (``--threshold``, ``--no-nonmax``, ...) to ``parser``.

        Every flag defaults to None ("not given"), so a config file's value survives an
        absent flag; the help text shows the real default.
        """
        group = (
            parser.add_argument_group(title) if hasattr(parser, "add_argument_group") else parser
        )
        for opt in OPTIONS.values():
            # a nullable option's help says what None resolves to; the others show theirs
            text = opt.help if opt.default is None else f"{opt.help} [default: {opt.default}]"
            if opt.kind is bool:
                group.add_argument(
                    opt.flag, action=argparse.BooleanOptionalAction, default=None, help=text
                )
                continue
            kind: Callable[[str], Any] = (lambda o: lambda s: _flag_value(o, s))(opt)
            metavar = None if opt.choices else opt.name.upper()
            group.add_argument(
                opt.flag, type=kind, default=None, metavar=metavar, choices=opt.choices, help=text
            )

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, *, base: DetectorConfig | None = None
    ) -> DetectorConfig:
        """``base`` with the flags of :meth:`add_arguments` that were given."""
        given = {k: getattr(args, k) for k in OPTIONS if getattr(args, k, None) is not None}
        return cls.from_mapping(given, base=base)

    @staticmethod
    def args_given(args: argparse.Namespace) -> dict[str, Any]:
        """The detector flags that were given on the command line, by option name."""
        return {k: getattr(args, k) for k in OPTIONS if getattr(args, k, None) is not None}


def _flag_value(opt: Option, text: str) -> Any:
    try:
        return opt.parse(text)
    except ParameterError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _check_names(values: Mapping[str, Any], allowed: Mapping[str, Any], what: str) -> None:
    unknown = sorted(set(values) - set(allowed))
    if unknown:
        raise ParameterError(
            f"unknown {what}(s) {', '.join(map(repr, unknown))}; known: {', '.join(allowed)}"
        )
