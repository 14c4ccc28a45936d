"""Issue 25: the tensor entry point, ``proin export`` (ONNX + onnxruntime parity on real val scenes),
and torch.export of a one-agent scene."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch_geometric.data import Batch

from conftest import REPO
from graphs import random_scene
from proin_pyg.export import TensorProIn, input_names, onnx_inputs
from proin_pyg.nn import ProIn

AV1_INPUTS = ["agent_x", "agent_pos", "agent_type", "lane_x", "lane_pos", "a2l_index", "a2l_attr",
              "l2a_index", "l2a_attr", "a2a_index", "a2a_attr", "lane_pre_1", "lane_suc_1",
              "lane_pre_2", "lane_suc_2", "lane_pre_4", "lane_suc_4", "lane_left", "lane_right"]
AV2_NET = dict(hist_steps=50, future_steps=60, lane_attr_dim=34, num_agent_types=10, dilations=[1, 2, 4, 8])


def _scene(agents: int, lanes: int, seed: int = 0, **kwargs):
    scene = random_scene(agents, lanes, seed=seed, **kwargs)
    del scene["lane", "to", "mode"], scene["mode"]  # as InteractionGraph builds scenes
    return scene


def test_onnx_inputs_are_named_in_order_with_empty_absent_relations() -> None:
    scene = _scene(3, 20)
    del scene["lane", "left", "lane"]
    del scene["agent", "to", "agent"].edge_attr  # computed as source - target position
    inputs = onnx_inputs(scene, ProIn(hidden=8).relations)
    assert list(inputs) == AV1_INPUTS
    assert inputs["lane_left"].shape == (2, 0) and inputs["lane_left"].dtype == torch.long
    ei, pos = scene["agent", "to", "agent"].edge_index, scene["agent"].pos
    for e in range(ei.size(1)):
        want = pos[ei[0, e]] - pos[ei[1, e]]
        assert torch.equal(inputs["a2a_attr"][e], want)
    assert inputs["agent_type"].dtype == torch.long and inputs["agent_type"].shape == (3,)


@pytest.mark.parametrize("net", [
    dict(),
    dict(AV2_NET, num_heads=2),
    dict(use_m2a_e=False, use_a2a=False, a2m_layers=0),
    dict(use_m2a_s=False, use_m2a_m=False, num_heads=3),
], ids=["av1", "av2-ensemble", "no-m2a_e-a2a-fusion", "one-stage-ensemble"])
def test_forward_is_forward_tensors(net: dict) -> None:
    """``ProIn.forward`` and the tensor entry point on :func:`onnx_inputs` give the same bits."""
    torch.manual_seed(0)
    model = ProIn(hidden=8, **net).eval()
    model.set_kernels("reference")
    scene = _scene(4, 30, seed=1, hist=net.get("hist_steps", 20), fut=net.get("future_steps", 30),
                   lane_attr_dim=net.get("lane_attr_dim", 4), num_agent_types=net.get("num_agent_types", 0),
                   dilations=net.get("dilations", (1, 2, 4)))
    with torch.no_grad():
        ref = model(scene)
        inputs = onnx_inputs(scene, model.relations)
        traj, prob = TensorProIn(model)(*(inputs[n] for n in input_names(model.relations)))
    h = model.num_heads
    assert traj.shape == (h, 4, 6, model.future_steps, 2) and prob.shape == (h, 4, 6)
    assert torch.equal(traj, ref.traj) and torch.equal(prob, ref.prob)


def test_torch_export_accepts_one_agent() -> None:
    """heads.py sized its views by N (``view(n, ...)``) and GroupedLinear's einsum special-cases
    N = 1: a one-agent scene now exports and runs as eager does."""
    torch.manual_seed(0)
    model = ProIn(hidden=8).eval()
    model.set_kernels("reference")
    scene = _scene(1, 30, seed=2)
    inputs = onnx_inputs(scene, model.relations)
    args = tuple(inputs[n] for n in input_names(model.relations))
    program = torch.export.export(TensorProIn(model).eval(), args, strict=False)
    traj, prob = program.module()(*args)
    with torch.no_grad():
        ref = model(scene)
    assert traj.shape == (1, 1, 6, 30, 2)
    torch.testing.assert_close(traj, ref.traj, rtol=0, atol=1e-5)
    torch.testing.assert_close(prob, ref.prob, rtol=0, atol=1e-6)


def test_export_without_the_packages_says_how_to_install(monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from proin_pyg import export_cli

    monkeypatch.setattr(export_cli, "missing_packages", lambda: ["onnxruntime"])
    assert export_cli.main_export(["--ckpt", "x.ckpt", "--out", "m.onnx"]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[export]"' in err and "onnxruntime" in err


@pytest.mark.slow
def test_importing_the_package_imports_no_onnx_module() -> None:
    code = ("import sys, proin_pyg, proin_pyg.cli, proin_pyg.export; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('onnx', 'onnxruntime', 'onnxscript', 'onnx_ir')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "PYTHONPATH": str(REPO / "src")})
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------- ONNX on real val scenes
def _real_scenes(fmt: str, av1_root: Path, av2_root: Path, net: dict) -> list:
    from proin_pyg.data import InteractionGraph
    from proin_pyg.forecast import load_scenario

    if fmt == "av1":
        paths, maps = sorted((av1_root / "forecasting_sample" / "data").glob("*.csv")), av1_root / "map_files"
    else:
        paths, maps = sorted(p for p in (av2_root / "val").iterdir() if p.is_dir()), None
    return [InteractionGraph()(load_scenario(p, maps, net)) for p in paths]


def _needs_onnx() -> None:
    for name in ("onnx", "onnxruntime", "onnxscript"):
        pytest.importorskip(name, reason=f"{name} is not installed: pip install -e \".[export]\"")


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["av1", "av2"])
def test_onnxruntime_equals_torch_on_real_val_scenes(fmt: str, av1_root: Path, av2_root: Path,
                                                      tmp_path: Path) -> None:
    _needs_onnx()
    from proin_pyg.export import compare, export_onnx
    from proin_pyg.export_cli import one_agent, without

    net = dict(hidden=8) if fmt == "av1" else dict(AV2_NET, hidden=16, num_heads=2)
    torch.manual_seed(0)
    model = ProIn(**net).eval()
    scenes = _real_scenes(fmt, av1_root, av2_root, net)
    description = export_onnx(model, Batch.from_data_list(scenes[:2]), tmp_path / "m.onnx")
    batches = {f"scene {i}": Batch.from_data_list([s]) for i, s in enumerate(scenes)}
    batches["all"] = Batch.from_data_list(scenes)
    batches.update({f"one agent {i}": Batch.from_data_list([one_agent(s)]) for i, s in enumerate(scenes[:2])})
    batches["no left/right"] = Batch.from_data_list([without(scenes[-1]), scenes[0]])
    results = compare(tmp_path / "m.onnx", model, batches)
    assert results["one agent 0"]["agents"] == 1
    for name, r in results.items():
        assert r["traj"] <= 1e-3 and r["prob"] <= 1e-4, (name, r)
    assert [i["name"] for i in description["inputs"]] == input_names(model.relations)


def _write_checkpoint(path: Path, net: dict) -> None:
    from proin_pyg.module import ProInModule

    torch.manual_seed(0)
    module = ProInModule(ProIn(**net))
    record: dict = {}
    module.on_save_checkpoint(record)
    torch.save({"state_dict": module.state_dict(), "proin_network": record["proin_network"],
                "hyper_parameters": dict(module.hparams)}, path)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["av1", "av2"])
def test_proin_export_writes_a_checked_model_and_its_description(fmt: str, av1_root: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """AV1 checked on the real sample (--scenes), AV2 on generated scenes of its format."""
    _needs_onnx()
    import onnxruntime as ort

    from proin_pyg.cli import main

    net = dict(hidden=8) if fmt == "av1" else dict(AV2_NET, hidden=8, num_heads=2)
    _write_checkpoint(tmp_path / "m.ckpt", net)
    scenes = (["--scenes", str(av1_root / "forecasting_sample" / "data"),
               "--map-dir", str(av1_root / "map_files")]
              if fmt == "av1" else ["--num-scenes", "3"])
    assert main(["export", "--ckpt", str(tmp_path / "m.ckpt"), "--out", str(tmp_path / "out" / "model.onnx"),
                 *scenes]) == 0
    assert "onnxruntime equals torch on 4 checks" in capsys.readouterr().out
    info = json.loads((tmp_path / "out" / "model.json").read_text())
    t, f, rel = (20, 30, 6 + 2) if fmt == "av1" else (50, 60, 8 + 2)
    assert (info["T"], info["F"], info["K"], info["H"]) == (t, f, 6, 1 if fmt == "av1" else 2)
    assert len(info["relations"]) == rel and info["relations"][-2:] == ["left", "right"]
    assert info["project_version"] == __import__("proin_pyg").__version__ and info["opset"] == 18
    session = ort.InferenceSession(str(tmp_path / "out" / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == [i["name"] for i in info["inputs"]]
    assert [o.name for o in session.get_outputs()] == ["traj", "prob"]
    assert session.get_inputs()[0].shape == ["N", t, 3] and info["inputs"][0]["shape"] == ["N", t, 3]
    assert {r["agents"] for r in info["check"]["results"].values()} >= {1}


# ---------------------------------------------------------------- the softmax maximum as ScatterND max
def test_index_max_is_the_per_target_maximum_and_minus_inf_without_entries() -> None:
    from proin_pyg.nn.sums import index_max

    src = torch.tensor([[1.0, -5.0], [3.0, -7.0], [-2.0, 4.0], [0.5, 0.5]])
    index = torch.tensor([2, 0, 2, 2])
    want = torch.tensor([[3.0, -7.0], [float("-inf"), float("-inf")], [1.0, 4.0]])  # by hand
    assert torch.equal(index_max(src, index, 3), want)


def test_exported_softmax_maximum_is_one_scatternd_max_equal_to_pyg(tmp_path: Path) -> None:
    """segment_softmax under ONNX export: its maximum is a ScatterND max (export.translations),
    no ScatterElements; onnxruntime equals PyG's softmax on other sizes than the example's."""
    _needs_onnx()
    import onnx
    from torch.export import Dim
    from torch_geometric.utils import softmax

    from proin_pyg.export import ort_session, translations
    from proin_pyg.nn.sums import segment_softmax

    class Softmax(torch.nn.Module):
        def forward(self, src: torch.Tensor, index: torch.Tensor, nodes: torch.Tensor) -> torch.Tensor:
            return segment_softmax(src, index, nodes.size(0))

    g = torch.Generator().manual_seed(0)
    src, index, nodes = 30 * torch.randn(50, 4, generator=g), torch.randint(0, 7, (50,), generator=g), torch.zeros(9)
    e, n = Dim("E"), Dim("N")
    torch.onnx.export(Softmax().eval(), (src, index, nodes), str(tmp_path / "s.onnx"), dynamo=True, opset_version=18,
                      dynamic_shapes=({0: e}, {0: e}, {0: n}), custom_translation_table=translations(),
                      verbose=False)
    ops = [(node.op_type, {a.name: a.s for a in node.attribute}.get("reduction"))
           for node in onnx.load(str(tmp_path / "s.onnx")).graph.node if node.op_type.startswith("Scatter")]
    assert sorted(ops) == [("ScatterND", b"add"), ("ScatterND", b"max")]
    session = ort_session(tmp_path / "s.onnx")
    for edges, targets in ((50, 9), (13, 20), (1, 3)):  # targets 7.. of (50, 9) and most of (13, 20) have no entry
        s, i = 30 * torch.randn(edges, 4, generator=g), torch.randint(0, targets, (edges,), generator=g)
        (got,) = session.run(None, {"src": s.numpy(), "index": i.numpy(), "nodes": torch.zeros(targets).numpy()})
        torch.testing.assert_close(torch.from_numpy(got), softmax(s, i, None, targets), rtol=1e-6, atol=1e-7)
