"""``doughlab ordering``: the paper's claim — IBC-Langevin > IBC-DFO > explicit BC — read across studies.

Every study (a ``reproduce`` run directory whose report is written, or a published one such as ``docs/quick``)
holds in ``results.json`` the paired differences of its own rows (``_comparisons``: the mean over the shared
(seed, configuration) episodes, the bootstrap CI and Student's t over the seeds). For each study, setting (the
rows named for the method: the study's setting; ``<method>@single-frame``: the paper's) and split this collects
the claim's three differences — IBC-DFO − BC, IBC-Langevin − BC, IBC-Langevin − IBC-DFO — and whether the three
means stand in the paper's order. The summary counts cells; it does not pool them: studies that share
demonstrations, training seeds and evaluation configurations are not independent measurements.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from doughlab.evaluation.context import SPLITS, ReproduceError
from doughlab.evaluation.methods import PAPER_SETTING
from doughlab.io import read_json

LEARNERS = ("bc", "ibc-dfo", "ibc-langevin")
"""The claim's three learners, in the paper's ascending order."""
PAIRS = (("ibc-dfo", "bc"), ("ibc-langevin", "bc"), ("ibc-langevin", "ibc-dfo"))
"""The claim's differences a − b; the paper's ordering makes each > 0."""
PAPER_SUFFIX = f"@{PAPER_SETTING}"


def pair_name(a: str, b: str) -> str:
    return f"{a} − {b}"


def study_ordering(study: str | Path, splits: Sequence[str] = SPLITS) -> list[dict[str, Any]]:
    """The claim's cells of one study: one dict per setting present and split, with ``means`` (learner →
    mean), ``pairs`` (``"a − b"`` → mean, ci95, resolved, ci95_seeds, resolved_seeds) and ``paper_order``
    (the three means ascend as the paper's). A setting lacking one of the three learners is left out."""
    root = Path(study)
    results = read_json(root / "results.json")
    if not isinstance(results, dict) or "_comparisons" not in results:
        raise ReproduceError(f"{root}: no results.json with paired comparisons (a reproduce run after its report "
                             "stage, or a published study)")
    meta = results.get("_meta") or {}
    setting = meta.get("setting")
    setting = setting.get("name") if isinstance(setting, dict) else setting
    by_pair = {(c["a"], c["b"], c["split"]): c for c in results["_comparisons"]}
    cells = []
    for suffix, name in (("", setting or "default"), (PAPER_SUFFIX, str(meta.get("paper_setting") or PAPER_SETTING))):
        rows = [m + suffix for m in LEARNERS]
        if not all(r in results for r in rows):
            continue
        for split in splits:
            pairs = {}
            for a, b in PAIRS:
                c = by_pair.get((a + suffix, b + suffix, split))
                if c is None:
                    break
                pairs[pair_name(a, b)] = {k: c.get(k) for k in ("mean", "ci95", "resolved", "ci95_seeds",
                                                                 "resolved_seeds")}
            else:
                means = {m: results[m + suffix].get(f"{split}_mean") for m in LEARNERS}
                cells.append({"study": str(root), "setting": name, "rows": suffix or "(default)", "split": split,
                              "seeds": meta.get("seeds"), "means": means, "pairs": pairs,
                              "paper_order": all(p["mean"] > 0 for p in pairs.values())})
    return cells


def ordering(studies: Sequence[str | Path], splits: Sequence[str] = SPLITS) -> dict[str, Any]:
    """Every study's cells (:func:`study_ordering`) and, per split and difference, how many cells are positive,
    resolved either way by the bootstrap, by the t over seeds and by both; how many hold the paper's order."""
    if not studies:
        raise ReproduceError("name at least one study")
    cells = []
    for s in studies:
        got = study_ordering(s, splits)
        if not got:
            raise ReproduceError(f"{s}: no setting of the study has all of {', '.join(LEARNERS)}")
        cells.extend(got)
    summary: dict[str, Any] = {}
    for split in splits:
        mine = [c for c in cells if c["split"] == split]
        per_pair = {}
        for a, b in PAIRS:
            ps = [c["pairs"][pair_name(a, b)] for c in mine]
            per_pair[pair_name(a, b)] = {
                "cells": len(ps), "positive": sum(p["mean"] > 0 for p in ps),
                "resolved_positive": sum(bool(p["resolved"]) and p["mean"] > 0 for p in ps),
                "resolved_negative": sum(bool(p["resolved"]) and p["mean"] < 0 for p in ps),
                "t_positive": sum(bool(p["resolved_seeds"]) and p["mean"] > 0 for p in ps),
                "t_negative": sum(bool(p["resolved_seeds"]) and p["mean"] < 0 for p in ps),
                "both_positive": sum(bool(p["resolved"] and p["resolved_seeds"]) and p["mean"] > 0 for p in ps),
                "both_negative": sum(bool(p["resolved"] and p["resolved_seeds"]) and p["mean"] < 0 for p in ps)}
        summary[split] = {"cells": len(mine), "paper_order": sum(c["paper_order"] for c in mine), "pairs": per_pair}
    return {"studies": [str(s) for s in studies], "cells": cells, "summary": summary}


def _cell_text(p: dict[str, Any]) -> str:
    mark = "**" if p["resolved"] and p.get("resolved_seeds") else ""
    lo, hi = p["ci95"]
    t = p.get("ci95_seeds")
    after = f" (t [{t[0]:+.2f}, {t[1]:+.2f}])" if t and p["resolved"] != p.get("resolved_seeds") else ""
    return f"{mark}{p['mean']:+.3f}{mark} [{lo:+.2f}, {hi:+.2f}]{after}"


def ordering_markdown(result: dict[str, Any]) -> str:
    """The cells as one table per split, then the counts."""
    out = ["# The paper's ordering across studies: IBC-Langevin > IBC-DFO > explicit BC", "",
           "Each cell: a study's paired difference over its (seed, configuration) episodes, bootstrap 95 % CI; "
           "in bold where the t over seeds resolves it too, the t interval shown where only one of the two "
           "resolves it. Studies that share demonstrations, seeds and evaluation configurations are not "
           "independent: the counts are counts, not a pooled estimate.", ""]
    pair_names = [pair_name(a, b) for a, b in PAIRS]
    for split, summ in result["summary"].items():
        out += [f"## {split}", "", "| study | setting | seeds | BC | IBC-DFO | IBC-Langevin | "
                + " | ".join(pair_names) + " | paper's order |", "|" + "---|" * (7 + len(pair_names))]
        for c in (c for c in result["cells"] if c["split"] == split):
            means = " | ".join(f"{c['means'][m]:.3f}" if c["means"][m] is not None else "–" for m in LEARNERS)
            diffs = " | ".join(_cell_text(c["pairs"][n]) for n in pair_names)
            out.append(f"| {c['study']} | {c['setting']} | {c['seeds']} | {means} | {diffs} | "
                       f"{'yes' if c['paper_order'] else 'no'} |")
        out += ["", f"{summ['paper_order']} of {summ['cells']} cells have the paper's order in their means."]
        for n, s in summ["pairs"].items():
            out.append(f"- {n}: positive in {s['positive']} of {s['cells']}; resolved by the bootstrap "
                       f"{s['resolved_positive']} positive, {s['resolved_negative']} negative; by the t over seeds "
                       f"{s['t_positive']} positive, {s['t_negative']} negative; by both "
                       f"{s['both_positive']} positive, {s['both_negative']} negative.")
        out.append("")
    return "\n".join(out)


__all__ = ["LEARNERS", "PAIRS", "ordering", "ordering_markdown", "study_ordering"]
