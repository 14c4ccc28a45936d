"""Whether a network fits the data (and a checkpoint's network the run's): the arguments the data
fixes, the mismatches between two sets of constructor arguments, and the lane relations of a batch
against those the network has weights for."""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["DATA_FIXED_ARGS", "network_mismatches", "lane_relation_mismatch", "same_value"]


def same_value(a: Any, b: Any) -> bool:
    """Equal values, a list and a tuple of the same items counting as equal."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return a == b


#: network arguments the data fixes (``ScenarioDataModule.network_args()`` gives them)
DATA_FIXED_ARGS = ("hist_steps", "future_steps", "num_modes", "lane_attr_dim", "num_agent_types",
                   "dilations")


def network_mismatches(network: Mapping[str, Any], data: Mapping[str, Any],
                       names: tuple[str, str] = ("network", "data")) -> list[str]:
    """``'key: network X, data Y'`` for every argument both name with different values.

    Args:
        network: the network's constructor arguments (``ProIn.init_args``).
        data: what the data fixes (``ScenarioDataModule.network_args()``), or a checkpoint's
            network arguments.
        names: how the message calls the two sides.
    """
    return [f"{key}: {names[0]} {network[key]!r}, {names[1]} {value!r}" for key, value in data.items()
            if key in network and not same_value(network[key], value)]


def lane_relation_mismatch(edge_types: Iterable[tuple[str, str, str]], relations: Sequence[str]
                           ) -> str | None:
    """Why lane->lane edges of a batch do not fit a network built for ``relations``, or None.

    The data must not hold a relation the network has no weights for (its edges would be
    dropped), and where it holds dilated relations (``pre_d`` / ``suc_d``) they must be the
    network's (a missing dilation would run the network without those edges). A relation absent
    everywhere else (``left`` / ``right`` of a hand-built graph) counts as no edges.
    """
    found = {rel for src, rel, dst in edge_types if src == dst == "lane"}
    unknown = sorted(found - set(relations))
    dilated = [r for r in relations if r.startswith(("pre_", "suc_"))]
    has_dilated = any(r.startswith(("pre_", "suc_")) for r in found)
    missing = [r for r in dilated if r not in found] if has_dilated else []
    if not unknown and not missing:
        return None
    parts = ([f"relations {', '.join(unknown)} the network has no weights for"] if unknown else []) + \
            ([f"no {', '.join(missing)} edges"] if missing else [])
    return (f"lane graph does not fit the network: the data has {' and '.join(parts)}; the network "
            f"is built for {', '.join(relations)}. Build data and network with the same dilations "
            "(the CLI takes them from the data section; a checkpoint fixes its own)")
