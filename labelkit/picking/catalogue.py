"""The suction cup catalogue: cups as data, each figure with its source.

The built-in catalogue is ``labelkit/picking/cups/*.toml`` (Schmalz SPB1 bellows cups,
10-50 mm); ``[eval.pick] catalogue = "my_cups.toml"`` adds a user's file (a path from the
working directory), whose cups join the built-in ones (a name may not repeat). A cup is
one ``[[cups]]`` table:

- ``name`` (str), ``lip_diameter_mm`` (the outer lip), and the holding force: either
  ``force_n`` at ``vacuum_kpa`` (kPa below ambient, the datasheet's rating) or
  ``effective_area_cm2``;
- optional: ``seal_diameter_mm`` (the lip's sealing line; default 0.9 x the lip),
  ``stroke_mm`` (the bellows' travel past first contact; default lip / 5),
  ``friction`` (the lip on a dry surface; default 0.5, Schmalz's guide value),
  ``mass_g``;
- ``[cups.sources]``: for every figure given, where it comes from: a datasheet
  (manufacturer and part number) or ``"estimated: ..."`` and how.

A cup without a lip or a force, a figure without a source, or a value out of range is
refused with one line naming the file, the cup and the field (``CatalogueError``).
Internally lengths are metres, areas m^2, forces N, pressures Pa, masses kg.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from schemas.errors import InputError

CUPS_DIR = Path(__file__).parent / "cups"
"""The built-in catalogue files (``*.toml``), read in sorted order."""

DEFAULT_CUP = "SPB1-30"
"""The table set's cup: the 30 mm bellows cup the benchmark's workspace is sized for."""

SEAL_OF_LIP = 0.9
"""Default sealing line / outer lip diameter (estimated: the lip edge's middle ring)."""
STROKE_OF_LIP = 0.2
"""Default bellows stroke / outer lip diameter (estimated: a 1.5-fold bellows)."""
DEFAULT_FRICTION = 0.5
"""Schmalz's guide friction coefficient for a lip on a dry surface."""

FIGURES = ("lip_diameter_mm", "seal_diameter_mm", "force_n", "vacuum_kpa",
           "effective_area_cm2", "stroke_mm", "friction", "mass_g")  # fmt: skip
KEYS = ("name", "sources", *FIGURES)


class CatalogueError(InputError):
    """A cup catalogue file is wrong; the message names the file, the cup and the field."""


@dataclass(frozen=True)
class Cup:
    """One catalogue cup, in SI units.

    lip_radius: m, the outer lip (the body that meets neighbours, the rim it peels
    about). seal_radius: m, the sealing line that must lie on the surface.
    effective_area: m^2 (holding force = area x vacuum). stroke: m, how far the
    bellows let a lip point travel past the first contact. friction: the lip's
    coefficient. mass: kg (None when not given). sources: figure -> its source.
    """

    name: str
    lip_radius: float
    seal_radius: float
    effective_area: float
    stroke: float
    friction: float
    mass: float | None = None
    sources: tuple[tuple[str, str], ...] = ()
    file: str = ""

    def force(self, vacuum_pa: float) -> float:
        """N: the theoretical holding force at ``vacuum_pa`` (Pa below ambient)."""
        return self.effective_area * vacuum_pa

    def tilt_tolerance_deg(self) -> float:
        """Degrees: the largest tilt of a flat face off the cup's axis that still seals.
        The lip's outer edge (radius ``lip_radius``) touches first on the low side; the
        sealing line's far point, ``seal_radius`` across the axis, must then reach the
        face within ``stroke``: atan(stroke / (lip_radius + seal_radius))."""
        return math.degrees(math.atan(self.stroke / (self.lip_radius + self.seal_radius)))


def _fail(file: str, cup: str, key: str, what: str) -> CatalogueError:
    return CatalogueError(f"{file}: cup {cup!r}: {key}: {what}")


def _positive(file: str, name: str, table: dict, key: str) -> float | None:
    if key not in table:
        return None
    value = table[key]
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value > 0):
        raise _fail(file, name, key, f"expected a positive number, got {value!r}")
    return float(value)


def parse_cup(table: dict, file: str) -> Cup:
    """One ``[[cups]]`` table of ``file`` as a ``Cup`` (``CatalogueError`` if wrong)."""
    name = table.get("name")
    if not isinstance(name, str) or not name:
        raise CatalogueError(f"{file}: a cup: name: expected a non-empty string, got {name!r}")
    unknown = sorted(set(table) - set(KEYS))
    if unknown:
        raise _fail(file, name, unknown[0], f"unknown field; expected one of {', '.join(KEYS)}")
    get = {key: _positive(file, name, table, key) for key in FIGURES}
    lip = get["lip_diameter_mm"]
    if lip is None:
        raise _fail(file, name, "lip_diameter_mm", "missing: every cup needs its outer lip")
    if get["effective_area_cm2"] is not None:
        area = get["effective_area_cm2"] * 1e-4
    elif get["force_n"] is not None and get["vacuum_kpa"] is not None:
        area = get["force_n"] / (get["vacuum_kpa"] * 1e3)
    else:
        raise _fail(file, name, "force_n", "missing: give force_n with vacuum_kpa, or "
                    "effective_area_cm2")  # fmt: skip
    seal = get["seal_diameter_mm"] or SEAL_OF_LIP * lip
    if seal > lip:
        raise _fail(file, name, "seal_diameter_mm", f"{seal} exceeds the lip ({lip} mm)")
    sources = table.get("sources", {})
    if not isinstance(sources, dict):
        raise _fail(file, name, "sources", "expected a table of figure = source")
    for key in FIGURES:
        if key in table and not (isinstance(sources.get(key), str) and sources[key].strip()):
            raise _fail(file, name, f"sources.{key}",
                        'missing: cite the datasheet or say "estimated: ..." and how')  # fmt: skip
    stroke = get["stroke_mm"] or STROKE_OF_LIP * lip
    friction = table.get("friction", DEFAULT_FRICTION)
    if not (isinstance(friction, int | float) and math.isfinite(friction) and friction >= 0):
        raise _fail(file, name, "friction", f"expected a number >= 0, got {friction!r}")
    mass = get["mass_g"]
    return Cup(name, lip / 2e3, seal / 2e3, area, stroke / 1e3, float(friction),
               None if mass is None else mass / 1e3,
               tuple(sorted(sources.items())), file)  # fmt: skip


def read_catalogue(path: Path) -> dict[str, Cup]:
    """The cups of one catalogue file, by name, in file order."""
    file = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CatalogueError(f"{file}: no such cup catalogue file") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise CatalogueError(f"{file}: not a readable TOML cup catalogue: {e}") from None
    tables = data.get("cups")
    if not isinstance(tables, list) or not tables:
        raise CatalogueError(f"{file}: cups: expected one or more [[cups]] tables")
    cups: dict[str, Cup] = {}
    for table in tables:
        cup = parse_cup(table, file)
        if cup.name in cups:
            raise _fail(file, cup.name, "name", "repeated")
        cups[cup.name] = cup
    return cups


@cache
def builtin_catalogue() -> dict[str, Cup]:
    """The built-in cups (``CUPS_DIR``), by name."""
    cups: dict[str, Cup] = {}
    for path in sorted(CUPS_DIR.glob("*.toml")):
        cups.update(read_catalogue(path))
    return cups


def catalogue(extra: str = "") -> dict[str, Cup]:
    """The built-in cups plus those of the user's file ``extra`` (a path; "" for none)."""
    cups = dict(builtin_catalogue())
    if extra:
        for name, cup in read_catalogue(Path(extra)).items():
            if name in cups:
                raise _fail(extra, name, "name", "already in the built-in catalogue")
            cups[name] = cup
    return cups
