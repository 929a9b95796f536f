"""The training loop on a tiny generated world: the loss goes down, a resumed run equals an
uninterrupted one, refinement freezes the local encoder, and the exported weights reproduce the
network without the similarity head."""

from __future__ import annotations

import json

import numpy as np
import torch

from regrace_slam.model.describe import describe
from regrace_slam.model.weights import load_weights
from regrace_slam.training.trainer import Trainer, lr_milestones

from .conftest import tiny_config


def test_loss_goes_down(places, tmp_path):
    train, val = places
    trainer = Trainer(tiny_config(), train, None, tmp_path)
    trainer.scale = 8.0
    trainer._set_stage("main")
    trainer._train_mode()
    rng = np.random.default_rng(0)
    batch = np.array([0, 10, 31, 45, 1, 11, 32, 46])  # 4 queries and a positive of each
    losses = [trainer.train_step(batch, rng)["loss"] for _ in range(25)]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5]), losses


def test_fit_logs_validation_every_epoch_and_writes_checkpoints(places, tmp_path):
    train, val = places
    trainer = Trainer(tiny_config(epochs=2, max_batches_per_epoch=3), train, val, tmp_path)
    history = trainer.fit()
    assert [h["epoch"] for h in history] == [1, 2]
    assert trainer.untrained is not None and trainer.untrained["queries"] > 0
    for h in history:
        assert h["batches"] == 3 and np.isfinite(h["loss"])
        assert 0.0 <= h["validation"]["recall@1"] <= 1.0
    assert (tmp_path / "checkpoint.pt").is_file()
    logged = json.loads((tmp_path / "history.json").read_text())
    assert len(logged["epochs"]) == 2 and logged["untrained"]["queries"] == trainer.untrained["queries"]
    assert trainer.scale > 0


def test_resume_repeats_an_uninterrupted_run(places, tmp_path):
    train, _ = places
    cfg = tiny_config(epochs=3, max_batches_per_epoch=2)
    straight = Trainer(cfg, train, None, tmp_path / "a")
    straight.fit()

    first = Trainer(
        cfg.model_copy(update={"training": cfg.training.model_copy(update={"epochs": 3})}),
        train,
        None,
        tmp_path / "b",
    )
    first._set_stage("main")
    first.scale = straight.scale
    first.run_epoch()  # one epoch, then a fresh process picks it up
    resumed = Trainer(cfg, train, None, tmp_path / "b")
    resumed.fit(resume=True)
    assert resumed.epoch == 3
    for (name, a), b in zip(
        straight.net.state_dict().items(), resumed.net.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=f"{name} differs after resuming")
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in straight.history]


def test_learning_rate_drops_at_half_and_three_quarters(places, tmp_path):
    assert lr_milestones(20) == [10, 15]
    assert lr_milestones(4) == [2, 3]
    train, _ = places
    trainer = Trainer(tiny_config(epochs=4, max_batches_per_epoch=1), train, None, tmp_path)
    trainer.fit()
    lrs = [h["lr"] for h in trainer.history]
    np.testing.assert_allclose(lrs, [1e-3, 1e-3, 1e-4, 1e-5])


def test_refinement_freezes_the_local_encoder(places, tmp_path):
    train, _ = places
    trainer = Trainer(tiny_config(epochs=1, refine_epochs=1, max_batches_per_epoch=2), train, None, tmp_path)
    trainer.scale = 8.0
    trainer.run_epoch()
    encoder = {k: v.clone() for k, v in trainer.net.encoder.state_dict().items()}
    graph = {k: v.clone() for k, v in trainer.net.egnn.state_dict().items()}
    log = trainer.run_epoch()
    assert log["stage"] == "refine" and log["lr"] == 1e-5
    for k, v in trainer.net.encoder.state_dict().items():
        torch.testing.assert_close(v, encoder[k], msg=f"encoder {k} changed")  # incl. batch-norm stats
    assert any(not torch.equal(v, graph[k]) for k, v in trainer.net.egnn.state_dict().items())


def test_export_holds_the_network_and_scale_but_no_head(places, tmp_path):
    train, val = places
    trainer = Trainer(tiny_config(epochs=1, max_batches_per_epoch=2), train, None, tmp_path)
    trainer.fit()
    path = trainer.export(metadata={"note": "tiny"})
    blob = torch.load(path, weights_only=True)
    assert not any(k.startswith("head") or "bilinear" in k for k in blob["state_dict"])
    assert "optimizer" not in blob
    model = load_weights(path)
    assert model.scale == trainer.scale and model.metadata == {"note": "tiny"}
    objs = [val.objects(k) for k in range(5)]
    mine = describe(objs, trainer.net, trainer.scale)
    theirs = describe(objs, model.net, model.scale)
    for a, b in zip(mine, theirs, strict=True):
        np.testing.assert_allclose(a.global_descriptor, b.global_descriptor, rtol=1e-5, atol=1e-6)
