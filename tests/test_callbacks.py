"""Lightning callbacks: loss components logging and the validation visualisation."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch import nn

pl = pytest.importorskip("pytorch_lightning")

from navsim_gmf.callbacks import FILENAME_FORMAT, LossComponentsLogger, VisualizationCallback  # noqa: E402

BATCH, MODES, POSES = 3, 4, 8


class FakeAgent(nn.Module):
    """Returns GMF-Drive-shaped predictions from the status feature (one parameter, so it has a device)."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))
        self.last_loss_components = {"bev_semantic": torch.tensor(2.0), "trajectory": torch.tensor(3.0)}
        self.modes_seen_training = []

    def forward(self, features):
        self.modes_seen_training.append(self.training)
        batch = features["status_feature"].shape[0]
        steps = torch.arange(1, POSES + 1, dtype=torch.float32)
        modes = torch.zeros(batch, 2, MODES, POSES, 3)
        modes[..., 0] = steps * self.scale
        return {"trajectory": modes[:, -1, 0], "mode_trajectories": modes, "mode_logits": torch.zeros(batch, 2, MODES),
                "mode_anchors": modes[:, 0, :, :, :2]}


def _batch():
    features = {"camera_feature": torch.rand(BATCH, 3, 16, 64), "lidar_feature": torch.rand(BATCH, 14, 16, 16),
                "status_feature": torch.zeros(BATCH, 8)}
    targets = {"trajectory": torch.zeros(BATCH, POSES, 3), "bev_semantic_map": torch.randint(0, 7, (BATCH, 32, 64))}
    return features, targets


def _trainer(tmp_path, epoch=0, sanity=False, zero=True):
    return SimpleNamespace(log_dir=str(tmp_path), is_global_zero=zero, sanity_checking=sanity, current_epoch=epoch)


def test_loss_components_logger_logs_each_component():
    calls = []
    module = SimpleNamespace(agent=FakeAgent(), log=lambda name, value, **kw: calls.append((name, float(value), kw)))
    logger = LossComponentsLogger()
    logger.on_train_batch_end(None, module, None, _batch(), 0)
    logger.on_validation_batch_end(None, module, None, _batch(), 0)
    assert [(name, value) for name, value, _ in calls] == [
        ("train/bev_semantic", 2.0), ("train/trajectory", 3.0), ("val/bev_semantic", 2.0), ("val/trajectory", 3.0)]
    assert all(kw["batch_size"] == BATCH for _, _, kw in calls)
    assert calls[0][2]["on_step"] and not calls[2][2]["on_step"]


def test_visualization_callback_writes_png_and_restores_mode(tmp_path):
    agent = FakeAgent().train()
    module = SimpleNamespace(agent=agent)
    callback = VisualizationCallback(num_samples=2)
    trainer = _trainer(tmp_path, epoch=4)
    callback.on_validation_epoch_start(trainer, module)
    callback.on_validation_batch_end(trainer, module, None, _batch(), 0)
    other = _batch()
    other[0]["camera_feature"][:] = 0.0
    callback.on_validation_batch_end(trainer, module, None, other, 1)  # only the first batch is kept
    assert callback._batch[0]["camera_feature"].shape[0] == 2
    callback.on_validation_epoch_end(trainer, module)
    expected = [tmp_path / "visualizations" / FILENAME_FORMAT.format(epoch=4, index=i) for i in range(2)]
    assert callback.written == expected and all(p.stat().st_size > 0 for p in expected)
    assert agent.modes_seen_training == [False] and agent.training  # drawn in eval mode, then restored


def test_visualization_callback_skips(tmp_path):
    module = SimpleNamespace(agent=FakeAgent())
    callback = VisualizationCallback(out_dir=tmp_path / "pics", every_n_epochs=2)
    for trainer in (_trainer(tmp_path, epoch=1), _trainer(tmp_path, sanity=True), _trainer(tmp_path, zero=False)):
        callback.on_validation_epoch_start(trainer, module)
        callback.on_validation_batch_end(trainer, module, None, _batch(), 0)
        callback.on_validation_epoch_end(trainer, module)
    assert callback.written == [] and not (tmp_path / "pics").exists()
    callback.on_validation_epoch_end(_trainer(tmp_path, epoch=2), module)  # no batch this epoch
    assert callback.written == []
    callback.on_validation_batch_end(None, module, None, _batch(), 0)
    callback.on_validation_epoch_end(_trainer(tmp_path, epoch=2), module)
    assert callback.written == [tmp_path / "pics" / FILENAME_FORMAT.format(epoch=2, index=0)]


def test_visualization_callback_validates_arguments():
    with pytest.raises(ValueError, match="num_samples"):
        VisualizationCallback(num_samples=0)
    with pytest.raises(ValueError, match="every_n_epochs"):
        VisualizationCallback(every_n_epochs=0)


class _Module(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.agent = FakeAgent()

    def training_step(self, batch, batch_idx):
        return self.agent(batch[0])["trajectory"].sum()

    def validation_step(self, batch, batch_idx):
        return self.agent(batch[0])["trajectory"].sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def test_visualization_callback_in_a_lightning_run(tmp_path):
    data = [_batch()]
    trainer = pl.Trainer(max_epochs=1, default_root_dir=str(tmp_path), logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=[VisualizationCallback()],
                         accelerator="cpu", num_sanity_val_steps=1)
    trainer.fit(_Module(), train_dataloaders=_loader(data), val_dataloaders=_loader(data))
    assert (tmp_path / "visualizations" / FILENAME_FORMAT.format(epoch=0, index=0)).is_file()


def _loader(batches):
    # Pre-batched (features, targets) pairs, as NAVSIM's dataloader yields them.
    return torch.utils.data.DataLoader(batches, batch_size=None)


def test_visualization_callback_pictures_draw_no_empty_legend(tmp_path, monkeypatch):
    import warnings

    from navsim_gmf import visualization as viz

    figures = []
    original = viz.sample_figure

    def keep(*args, **kwargs):
        figures.append(original(*args, **kwargs))
        return figures[-1]

    monkeypatch.setattr(viz, "sample_figure", keep)
    callback = VisualizationCallback(out_dir=tmp_path)
    with warnings.catch_warnings():
        # A batch has no camera calibration: the camera panel has no trajectory, so no legend (matplotlib
        # warns "No artists with labels found to put in legend" for an empty one).
        warnings.simplefilter("error")
        paths = callback.draw(SimpleNamespace(agent=FakeAgent()), _batch(), tmp_path, epoch=0)
    assert len(paths) == BATCH == len(figures)
    camera = [ax for ax in figures[0].axes if ax.get_label() == viz.CAMERA_PANEL][0]
    assert camera.get_legend() is None and "not projected" in camera.get_title()
    # The LiDAR panel's colour bar names the channel drawn (14 channels: the 14-D pillars' max_z).
    assert [ax.get_ylabel() for ax in figures[0].axes if ax.get_label() == "<colorbar>"] == ["max_z / 8 m"]
