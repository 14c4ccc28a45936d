"""Former home of three kinds of checks, now each in its own module; the old names stay importable:

* non-finite inputs of a batch: :mod:`proin_pyg.finite_inputs` (``non_finite_inputs``,
  ``sanitize_inputs``);
* the scenario ids of a batch: :mod:`proin_pyg.scenario_names` (``scenario_names``);
* network against data: :mod:`proin_pyg.network_fit` (``DATA_FIXED_ARGS``, ``network_mismatches``,
  ``lane_relation_mismatch``, ``same_value``, formerly ``_same``).
"""
from __future__ import annotations

from proin_pyg.finite_inputs import non_finite_inputs, sanitize_inputs
from proin_pyg.network_fit import DATA_FIXED_ARGS, lane_relation_mismatch, network_mismatches, same_value
from proin_pyg.scenario_names import scenario_names

_same = same_value  #: the former private name

__all__ = ["non_finite_inputs", "sanitize_inputs", "scenario_names", "DATA_FIXED_ARGS", "network_mismatches",
           "lane_relation_mismatch", "same_value"]
