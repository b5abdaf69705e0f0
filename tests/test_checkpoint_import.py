"""Importing DiffusionDrive's / TransFuser's weights, and warm starts (no DiffusionDrive needed).

The whole key map is checked against DiffusionDrive's and NAVSIM's own models in
test_diffusiondrive_parity.py and test_transfuser_parity.py; these tests pin the transforms a rename
cannot do (stacked attention projections, TransFuser's separate q / k / v) and the error paths.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from navsim_gmf.checkpoint import (
    CheckpointError,
    convert_state_dict,
    import_checkpoint,
    read_state_dict,
    warm_start,
)
from navsim_gmf.tools.cli import main as cli_main
from navsim_gmf.model.heads import Float32MultiheadAttention, TransformerDecoderLayer

D = 16


def test_stacked_attention_projection_is_split_into_an_equivalent_attention():
    torch.manual_seed(0)
    reference = nn.MultiheadAttention(D, 4, batch_first=True).double()
    prefix = "_trajectory_head.diff_decoder.layers.1.cross_agent_attention."
    converted = convert_state_dict({prefix + k: v for k, v in reference.state_dict().items()}, "diffusiondrive")
    ours = Float32MultiheadAttention(D, 4).double()
    ours.load_state_dict({k.split("agent_attention.", 1)[1]: v for k, v in converted.items()}, strict=True)
    query, memory = torch.randn(2, 5, D, dtype=torch.float64), torch.randn(2, 7, D, dtype=torch.float64)
    torch.testing.assert_close(ours(query, memory, memory), reference(query, memory, memory)[0], rtol=1e-12, atol=1e-12)


def test_transformer_decoder_layer_converts_into_the_neck_layer():
    torch.manual_seed(1)
    reference = nn.TransformerDecoderLayer(D, 4, dim_feedforward=32, dropout=0.0, batch_first=True).double().eval()
    converted = convert_state_dict({f"_tf_decoder.layers.2.{k}": v for k, v in reference.state_dict().items()},
                                   "transfuser")
    assert all(key.startswith("model.neck.layers.2.") for key in converted)
    ours = TransformerDecoderLayer(D, 4, 32, 0.0).double().eval()
    ours.load_state_dict({k[len("model.neck.layers.2."):]: v for k, v in converted.items()}, strict=True)
    x, memory = torch.randn(2, 6, D, dtype=torch.float64), torch.randn(2, 9, D, dtype=torch.float64)
    torch.testing.assert_close(ours(x, memory), reference(x, memory), rtol=1e-10, atol=1e-10)


def test_transfuser_gpt_query_key_value_are_fused_in_that_order():
    parts = {name: torch.full((4, 4), float(index)) for index, name in enumerate(("query", "key", "value"))}
    state = {f"agent._transfuser_model._backbone.transformers.3.blocks.1.attn.{name}.weight": value
             for name, value in parts.items()}
    converted = convert_state_dict(state, "transfuser")
    fused = converted["model.backbone.fusion_stages.3.module.blocks.1.attention.qkv.weight"]
    assert fused.shape == (12, 4)
    torch.testing.assert_close(fused, torch.cat([parts["query"], parts["key"], parts["value"]]))
    del state[next(iter(state))]
    with pytest.raises(ValueError, match=r"attn\.query\.weight \(missing\)"):
        convert_state_dict(state, "transfuser")


def test_renames_prefixes_skips_and_unknown_keys():
    tensor = torch.zeros(3)
    bare = {"_backbone.c5_conv.weight": tensor, "_agent_head._mlp_label.0.bias": tensor,
            "_trajectory_head.plan_anchor": torch.zeros(20, 8, 2), "bev_proj.2.weight": tensor}
    expected = {"model.backbone.lateral_conv.weight", "model.agent_head.mlp_label.bias",
                "model.planner.anchors", "model.planner.bev_value.proj.2.weight"}
    assert set(convert_state_dict(bare, "diffusiondrive")) == expected
    lightning = {f"agent._transfuser_model.{k}": v for k, v in bare.items()}
    assert set(convert_state_dict(lightning, "diffusiondrive")) == expected
    # NAVSIM TransFuser's own MLP trajectory head has no counterpart: skipped for "transfuser" only.
    tf = {"_trajectory_head._mlp.0.weight": tensor, "_bev_semantic_head.2.bias": tensor}
    assert set(convert_state_dict(tf, "transfuser")) == {"model.bev_head.classifier.bias"}
    with pytest.raises(ValueError, match=r"_trajectory_head\._mlp\.0\.weight"):
        convert_state_dict(tf, "diffusiondrive")
    with pytest.raises(ValueError, match="source"):
        convert_state_dict(bare, "uniad")


def test_import_checkpoint_cli_writes_safetensors(tmp_path, capsys):
    source = tmp_path / "dd.ckpt"
    torch.save({"state_dict": {"agent._transfuser_model._status_encoding.weight": torch.ones(4, 8)},
                "epoch": 99}, source)
    out = tmp_path / "converted.safetensors"
    assert cli_main(["import-checkpoint", "--from", "diffusiondrive", str(source), "--out", str(out)]) == 0
    assert "gmf_drive_diffusiondrive" in capsys.readouterr().out
    state = read_state_dict(out)
    assert set(state) == {"model.neck.status_encoding.weight"}
    torch.testing.assert_close(state["model.neck.status_encoding.weight"], torch.ones(4, 8))
    with pytest.raises(ValueError, match="safetensors"):
        import_checkpoint(source, tmp_path / "converted.pt", "diffusiondrive")


def _tiny_model():
    return nn.ModuleDict({"model": nn.ModuleDict({"a": nn.Linear(3, 2), "b": nn.Linear(2, 2)})})


def test_warm_start_loads_what_matches_and_reports(tmp_path):
    source, target = _tiny_model(), _tiny_model()
    state = dict(source.state_dict())
    state["model.b.weight"] = torch.zeros(5, 5)  # shape differs: skipped
    state["model.c.weight"] = torch.zeros(1)  # not in the model: skipped
    path = tmp_path / "init.pt"
    torch.save(state, path)
    before_b = target.model.b.weight.clone()
    report = warm_start(target, path)
    assert report.loaded == ["model.a.bias", "model.a.weight", "model.b.bias"]
    assert report.skipped == ["model.b.weight", "model.c.weight"] and report.new == ["model.b.weight"]
    assert torch.equal(target.model.a.weight, source.model.a.weight) and torch.equal(target.model.b.weight, before_b)
    assert "loaded 3, skipped 2" in report.summary()
    torch.save({"other.weight": torch.zeros(1)}, path)
    with pytest.raises(CheckpointError, match="none of its 1 tensors"):
        warm_start(target, path)


def test_agent_init_from_warm_starts_and_respects_its_own_anchors(tmp_path):
    from navsim_gmf.agent import GMFDriveAgent
    from navsim_gmf.tools.presets import preset

    overrides = dict(preset("small_cpu"), use_builtin_anchors=True)
    donor = GMFDriveAgent(overrides)
    with torch.no_grad():
        donor.model.planner.anchors.add_(1.0)
    path = tmp_path / "donor.pt"
    torch.save(donor.state_dict(), path)
    variant = dict(overrides, init_from=str(path))
    variant["backbone"] = dict(overrides["backbone"], fusion={"variant": "sa"})
    agent = GMFDriveAgent(variant)
    assert torch.equal(agent.model.neck.query_embedding, donor.model.neck.query_embedding)
    assert torch.equal(agent.model.planner.layers[1].reg_head[-1].weight, donor.model.planner.layers[1].reg_head[-1].weight)
    # use_builtin_anchors names the anchors: the file's do not replace them.
    assert not torch.equal(agent.model.planner.anchors, donor.model.planner.anchors)
    placeholder = GMFDriveAgent({**{k: v for k, v in variant.items() if k != "use_builtin_anchors"}})
    assert torch.equal(placeholder.model.planner.anchors, donor.model.planner.anchors)
    assert placeholder.anchors_source == "checkpoint"
