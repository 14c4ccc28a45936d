"""Files split or renamed (issue 27 item 4): the old import paths that configs, checkpoints and code
name keep working, and name the same objects as the new ones."""
from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest


def test_plot_callback_is_a_plain_class_built_from_the_configs_yaml() -> None:
    pl = pytest.importorskip("lightning.pytorch")
    from jsonargparse import ArgumentParser

    from proin_pyg.viz import PlotCallback
    from proin_pyg.viz.callback import PlotCallback as Same

    assert PlotCallback is Same and isinstance(PlotCallback, type) and issubclass(PlotCallback, pl.Callback)
    parser = ArgumentParser()
    parser.add_argument("--callbacks", type=list[pl.Callback])
    cfg = parser.parse_string("callbacks:\n  - class_path: proin_pyg.viz.PlotCallback\n"
                              "    init_args: {every_n_epochs: 5, num_scenes: 2}\n")
    assert "class_path: proin_pyg.viz.PlotCallback" in parser.dump(cfg)  # what saved configs name
    (callback,) = parser.instantiate(cfg).callbacks
    assert type(callback) is PlotCallback and (callback.every_n_epochs, callback.num_scenes) == (5, 2)


@pytest.mark.slow
def test_importing_the_drawing_does_not_import_lightning() -> None:
    code = "import sys, proin_pyg.viz; print(any(m.startswith('lightning') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_old_module_paths_re_export_the_moved_names() -> None:
    from proin_pyg import checks, finite_inputs, forecasts, module, network_fit, report, scenario_names

    for name in ("focal_predictions", "constant_velocity_fallback", "focal_forecasts"):
        assert getattr(module, name) is getattr(forecasts, name)
    assert module._focal_scenes is forecasts.focal_scenes
    assert module._finite_or_none is report.finite_or_none
    assert module.ProInModule.__module__ == "proin_pyg.module"
    for name in ("non_finite_inputs", "sanitize_inputs"):
        assert getattr(checks, name) is getattr(finite_inputs, name)
    assert checks.scenario_names is scenario_names.scenario_names
    for name in ("DATA_FIXED_ARGS", "network_mismatches", "lane_relation_mismatch", "same_value"):
        assert getattr(checks, name) is getattr(network_fit, name)
    assert checks._same is network_fit.same_value
    from proin_pyg.io.prediction_writer import SubmissionWriter  # noqa: F401 (configs name it)


def test_the_renamed_checkpoint_reader_keeps_its_old_path_with_a_deprecation_warning() -> None:
    from proin_pyg import checkpoint_files

    sys.modules.pop("proin_pyg.checkpoint", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        old = importlib.import_module("proin_pyg.checkpoint")
    assert any(issubclass(w.category, DeprecationWarning) and "checkpoint_files" in str(w.message)
               for w in caught)
    for name in ("CheckpointError", "read_checkpoint", "weights_mismatch"):
        assert getattr(old, name) is getattr(checkpoint_files, name)
    from proin_pyg import cli_checkpoint

    assert cli_checkpoint.apply_checkpoint is cli_checkpoint.apply_checkpoint_network
    assert cli_checkpoint.checkpoint_dirpaths is cli_checkpoint.model_checkpoint_dirs
