"""Inference weights: exact round trip (network, scale, config), one clear error per bad file, and the
shipped-weights lookup."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from regrace_slam.config import ModelConfig
from regrace_slam.errors import InputError
from regrace_slam.model import weights as weights_mod
from regrace_slam.model.describe import Describer, describe
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.weights import load_default, load_model, load_weights, save_weights

SMALL = ModelConfig(points_per_object=32, stage_points=[32, 16], stage_neighbours=[8, 8])


@pytest.fixture(scope="module")
def trained_like():
    torch.manual_seed(0)
    net = RegraceNet(SMALL)
    with torch.no_grad():  # move batch-norm statistics and GeM p away from their initial values
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
        net.pool.p.fill_(2.5)
    return net.eval()


def test_round_trip_gives_identical_descriptors(tmp_path, trained_like, street):
    path = tmp_path / "w.pt"
    save_weights(path, trained_like, 7.5, {"seed": 3})
    model = load_weights(path)
    assert model.scale == 7.5 and model.metadata == {"seed": 3}
    assert model.config.points_per_object == 32 and model.config.weights == str(path)
    assert not model.net.training
    a = describe(street.objects[:3], trained_like, 7.5)
    b = Describer(model)(street.objects[:3])
    for x, y in zip(a, b, strict=True):
        assert x.submap_id == y.submap_id
        np.testing.assert_array_equal(x.global_descriptor, y.global_descriptor)
        np.testing.assert_array_equal(x.object_features, y.object_features)


def test_load_model_prefers_the_configured_file(tmp_path, trained_like):
    path = tmp_path / "mine.pt"
    save_weights(path, trained_like, 2.0)
    assert load_model(ModelConfig(weights=str(path))).scale == 2.0


def test_bad_files_are_one_clear_error(tmp_path, trained_like):
    with pytest.raises(InputError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="junk.pt"):
        load_weights(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(InputError, match="not a REGRACE weights file"):
        load_weights(other)
    path = tmp_path / "w.pt"
    save_weights(path, trained_like, 1.0)
    blob = torch.load(path, weights_only=True)
    blob["model_config"]["stage_channels"] = [16, 32, 64]
    torch.save(blob, path)
    with pytest.raises(InputError, match="do not match"):
        load_weights(path)


def test_scale_must_be_positive(tmp_path, trained_like):
    with pytest.raises(ValueError):
        save_weights(tmp_path / "w.pt", trained_like, 0.0)


def test_missing_shipped_weights_say_how_to_get_them(tmp_path, monkeypatch):
    monkeypatch.setattr(weights_mod, "DEFAULT_WEIGHTS", tmp_path / "none.pt")
    with pytest.raises(InputError, match="regrace-slam train"):
        load_default()


def test_shipped_weights_load_when_present():
    if not weights_mod.DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"no shipped weights at {weights_mod.DEFAULT_WEIGHTS}")
    model = load_default()
    assert model.scale > 0 and model.net.descriptor_dim == 256
    assert "validation_trained" in model.metadata


def test_describe_keeps_object_order_and_mode(trained_like, street):
    trained_like.train()
    out = describe(street.objects[:4], trained_like, 5.0, batch_size=3)
    assert trained_like.training, "mode restored"
    trained_like.eval()
    for d, s in zip(out, street.objects[:4], strict=True):
        assert d.submap_id == s.submap_id
        assert d.global_descriptor.shape == (256,) and d.global_descriptor.dtype == np.float32
        assert d.object_features.shape == (len(s), 128)  # RIConv++ features, the paper's
    single = describe([street.objects[2]], trained_like, 5.0)[0]
    np.testing.assert_allclose(single.object_features, out[2].object_features, rtol=1e-4, atol=1e-5)


def test_riconv_features_depend_on_the_object_alone_and_node_features_on_its_neighbours(trained_like, street):
    """The paper matches objects on RIConv++ features: the same object gives the same ones whatever
    else the submap holds; the post-EGNN node features (selectable for comparison) do not."""
    full = street.objects[2]
    keep = np.arange(len(full)) % 2 == 0
    half = type(full)(**{**full.__dict__, **{k: getattr(full, k)[keep] for k in
                                              ("centres", "points", "normals", "labels", "voxel_counts")}})
    for features, same in (("riconv", True), ("node", False)):
        a = describe([full], trained_like, 5.0, object_features=features)[0].object_features[keep]
        b = describe([half], trained_like, 5.0, object_features=features)[0].object_features
        assert np.allclose(a, b, rtol=1e-4, atol=1e-5) == same, features
    assert describe([full], trained_like, 5.0, object_features="node")[0].object_features.shape[1] == 256
