"""Choices shared by several commands."""

from enum import StrEnum

from doughlab.tasks.presets import PRESET_NAMES

Preset = StrEnum("Preset", {name: name for name in PRESET_NAMES})
"""``--preset`` choices: the names of :data:`doughlab.tasks.presets.PRESETS` (the one preset registry)."""

PRESET_HELP = " | ".join(PRESET_NAMES)


class Encoder(StrEnum):
    pointnet2 = "pointnet2"
    pointnet = "pointnet"
