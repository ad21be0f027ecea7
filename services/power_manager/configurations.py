"""Source configurations as relay patterns S1–S4 (thesis §4.4, Fig. 43; §5.2).

Relay mapping (thesis Fig. 43, agreed bus interface): S1 battery1, S2 battery2, S3 supercap,
S4 fuel_cell. The thesis tests four combinations (§5.2.1–5.2.4, Table 10): battery,
battery + supercapacitor, battery + fuel cell and battery + supercapacitor + fuel cell. "battery"
always means the ACTIVE pack; the other pack is the backup, held in reserve (relay open) until a
collapse alarm switches over to it (§5.3.2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import get_args

from common.messages import SOURCES, Configuration, RelayCommand, RelayState

CONFIGURATIONS: tuple[str, ...] = get_args(Configuration)
# Spellings accepted from users and files (Table 10 CSV spells the sources out).
_ALIASES = {
    "battery+supercap": "battery+sc", "battery+fuel_cell": "battery+fc",
    "battery+supercap+fuel_cell": "battery+sc+fc", "battery+fc+sc": "battery+sc+fc",
    "b": "battery", "b+sc": "battery+sc", "b+fc": "battery+fc", "b+sc+fc": "battery+sc+fc",
}


def parse_configuration(text: str) -> str:
    """Canonical configuration name; ValueError with a one-line message otherwise."""
    name = text.strip().lower().replace(" ", "")
    name = _ALIASES.get(name, name)
    if name not in CONFIGURATIONS:
        raise ValueError(f"unknown source configuration {text!r} (one of: {', '.join(CONFIGURATIONS)})")
    return name


def backup_of(pack: str) -> str:
    if pack == "battery1":
        return "battery2"
    if pack == "battery2":
        return "battery1"
    raise ValueError(f"unknown pack {pack!r} (battery1 or battery2)")


@dataclass(frozen=True)
class Pattern:
    """One relay pattern: True = contact closed (source connected to the bus)."""

    battery1: bool = False
    battery2: bool = False
    supercap: bool = False
    fuel_cell: bool = False

    @classmethod
    def of(cls, sources: set[str] | frozenset[str] | list[str] | tuple[str, ...]) -> Pattern:
        unknown = set(sources) - set(SOURCES)
        if unknown:
            raise ValueError(f"unknown source(s) {sorted(unknown)}")
        return cls(**{s: s in sources for s in SOURCES})

    @classmethod
    def from_message(cls, msg: RelayState | RelayCommand) -> Pattern:
        return cls(msg.battery1, msg.battery2, msg.supercap, msg.fuel_cell)

    @property
    def closed(self) -> frozenset[str]:
        return frozenset(s for s in SOURCES if getattr(self, s))

    def __or__(self, other: Pattern) -> Pattern:
        return Pattern.of(self.closed | other.closed)

    def as_dict(self) -> dict[str, bool]:
        return {s: getattr(self, s) for s in SOURCES}

    def describe(self) -> str:
        """E.g. ``S1 battery1 + S4 fuel_cell`` (or ``all open``)."""
        names = [f"S{i + 1} {s}" for i, s in enumerate(SOURCES) if getattr(self, s)]
        return " + ".join(names) if names else "all open"


def pattern_for(configuration: str, active_pack: str) -> Pattern:
    """The relay pattern of a configuration with ``active_pack`` as "the battery"."""
    configuration = parse_configuration(configuration)
    backup_of(active_pack)  # validates the pack name
    sources = {active_pack}
    parts = configuration.split("+")[1:]
    if "sc" in parts:
        sources.add("supercap")
    if "fc" in parts:
        sources.add("fuel_cell")
    return Pattern.of(sources)
