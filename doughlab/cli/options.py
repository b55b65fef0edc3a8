"""Choices shared by several commands."""

from enum import StrEnum


class Preset(StrEnum):
    tiny = "tiny"
    quick = "quick"
    paper = "paper"


class Encoder(StrEnum):
    pointnet2 = "pointnet2"
    pointnet = "pointnet"
