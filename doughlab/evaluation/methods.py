"""The rows of the study: which methods ``reproduce`` trains and evaluates, their labels and the paper's numbers.

A row is one :class:`Method` entry of :data:`REGISTRY`: a name (the ``results.json`` key), a label, how it is
trained (``train``: a trainer of :data:`doughlab.evaluation.stages.train.TRAINERS`, or None for an agent that
needs no training), the agent it is evaluated as, and ``options`` handed to the trainer. Adding a method is one
entry of :data:`ROWS`; a second setting of an existing method is one :func:`variant` entry named
``<method>@<tag>``, e.g. ``variant(BC, "single-frame", "single frame", obs="single-frame")`` → ``bc@single-frame``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from doughlab.errors import UnknownNameError


@dataclass(frozen=True)
class Method:
    """One row of the results table.

    name: ``results.json`` key (``<base>@<tag>`` for a variant); label: the table's text; train: the trainer
    (``imitation``: :func:`doughlab.policies.data.train_from_store` with policy kind ``options["policy"]``,
    default ``name``; ``sac``: :func:`doughlab.rl.train_sac`; None: evaluated as the special agent ``agent``
    once, without a training seed); options: handed to the trainer; paper: the paper's held-out
    (mean, std), None where it reports nothing; baseline: an extra row outside ``results.json`` (it goes
    to ``run.json``); rank: position in the table (ascending; ties keep the registry's order).
    """

    name: str
    label: str
    train: str | None
    agent: str = "checkpoint"
    options: Mapping[str, Any] = field(default_factory=dict)
    paper: tuple[float, float] | None = None
    baseline: bool = False
    rank: int = 50

    def __post_init__(self) -> None:
        if self.train is None and self.agent == "checkpoint":
            raise ValueError(f"method {self.name!r}: an untrained method needs a special agent")
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))

    @property
    def seedless(self) -> bool:
        """Evaluated once (seed 0): it does not depend on a training seed."""
        return self.train is None

    @property
    def policy(self) -> str:
        """Policy kind an imitation trainer trains (``options["policy"]``, default the base name)."""
        return str(self.options.get("policy", self.name.split("@")[0]))

    def describe(self) -> dict[str, Any]:
        """The plain-data description the report gets (:mod:`doughlab.evaluation.report`)."""
        return {"label": self.label, "paper": list(self.paper) if self.paper else None, "baseline": self.baseline,
                "rank": self.rank}


def variant(base: Method, tag: str, label: str, **options: Any) -> Method:
    """Row ``<base>@<tag>``: ``base`` trained with ``options`` added (its label gets ``(label)``)."""
    return dataclasses.replace(base, name=f"{base.name}@{tag}", label=f"{base.label} ({label})",
                               options={"policy": base.policy, **base.options, **options}, paper=None,
                               rank=base.rank + 1)


BC = Method("bc", "Explicit BC (MSE)", train="imitation", paper=(0.48, 0.15), rank=10)
GAUSSIAN_BC = Method("bc-gaussian", "Explicit BC (Gaussian NLL)", train="imitation", rank=12)
IBC_DFO = Method("ibc-dfo", "IBC (grad-free, DFO)", train="imitation", paper=(0.50, 0.05), rank=30)
IBC_LANGEVIN = Method("ibc-langevin", "IBC (Langevin)", train="imitation", paper=(0.65, 0.10), rank=40)
DIFFUSION = Method("diffusion", "Diffusion policy", train="imitation", rank=45)
IMITATION = (BC, GAUSSIAN_BC, IBC_DFO, IBC_LANGEVIN, DIFFUSION)
PAPER_SETTING = "single-frame"
"""Every imitation learner runs twice: in the study's setting (:attr:`ReproduceSettings.setting`, rows named for
the method) and in the paper's (one frame, one action: rows ``<method>@single-frame``), the ablation that shows
what the observation history and the action chunks bring."""
ROWS: tuple[Method, ...] = (
    Method("expert", "Expert (trajectory optimisation)", train=None, agent="expert", paper=(0.69, 0.05), rank=90),
    *IMITATION,
    *(variant(m, PAPER_SETTING, "single frame", setting=PAPER_SETTING) for m in IMITATION),
    Method("sac", "SAC", train="sac", paper=(0.25, 0.12), rank=20),
    Method("scripted", "Scripted warm start", train=None, agent="scripted", rank=100),
)
"""Every method ``reproduce`` knows, in run order (demonstrations, training and evaluation go in this order)."""
REGISTRY: dict[str, Method] = {m.name: m for m in ROWS}

METHODS = tuple(m.name for m in ROWS if not m.baseline)
"""The methods of the results table (``results.json`` keys)."""
BASELINES = tuple(m.name for m in ROWS if m.baseline)
"""Extra rows outside ``results.json`` (none today: the scripted warm start is evaluated like the others)."""
LEARNED = tuple(m.name for m in ROWS if m.train == "imitation")
SEEDLESS = tuple(m.name for m in ROWS if m.seedless)
LABELS = {m.name: m.label for m in ROWS}
PAPER_RESULTS = {m.name: m.paper for m in ROWS if m.paper}
"""The paper's held-out results (mean ± std, 10 held-out configurations); Gaussian BC is not reported."""


def get_method(name: str) -> Method:
    """The registry entry of ``name``."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise UnknownNameError(f"unknown method {name!r}; choose from {list(REGISTRY)}") from None
