"""Submap objects -> descriptors, in batches of submaps, for the loop detector."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from regrace_slam.model.batching import collate
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.model.weights import TrainedModel
from regrace_slam.objects.types import SubmapObjects

OBJECT_FEATURES = ("riconv", "node")


def describe(
    objects: Sequence[SubmapObjects],
    net: RegraceNet,
    scale: float,
    batch_size: int = 16,
    object_features: str = "riconv",
) -> list[SubmapDescriptor]:
    """Global descriptor and per-object features of every submap.

    ``object_features`` picks the features the loop stages match objects on: ``riconv``, each
    object's RIConv++ encoding (the paper's and its reference code's choice: it depends on the object
    alone, so it repeats between visits), or ``node``, the post-EGNN node-head outputs that GeM pools
    into the global descriptor (they depend on each submap's neighbour set). Runs in eval mode on the
    network's device and dtype; the network's mode is restored after."""
    if object_features not in OBJECT_FEATURES:
        raise ValueError(f"object_features must be one of {OBJECT_FEATURES}, not {object_features!r}")
    param = next(net.parameters())
    was_training = net.training
    net.eval()
    out: list[SubmapDescriptor] = []
    try:
        with torch.inference_mode():
            for start in range(0, len(objects), batch_size):
                chunk = objects[start : start + batch_size]
                batch = collate(chunk, scale, net.cfg.points_per_object, dtype=param.dtype).to(param.device)
                glob, nodes, local = net(batch, encoded=True)
                glob = glob.float().cpu().numpy()
                feats = (local if object_features == "riconv" else nodes).float().cpu().numpy()
                split = np.cumsum([len(s) for s in chunk])[:-1]
                for s, g, f in zip(chunk, glob, np.split(feats, split), strict=True):
                    out.append(SubmapDescriptor(s.submap_id, g, f))
    finally:
        net.train(was_training)
    return out


class Describer:
    """A trained network bound to its scale: ``describer(objects)`` -> descriptors."""

    def __init__(self, model: TrainedModel, batch_size: int = 16, object_features: str = "riconv"):
        self.model = model
        self.batch_size = batch_size
        self.object_features = object_features

    def __call__(self, objects: Sequence[SubmapObjects]) -> list[SubmapDescriptor]:
        return describe(objects, self.model.net, self.model.scale, self.batch_size, self.object_features)

    def one(self, objects: SubmapObjects) -> SubmapDescriptor:
        return self([objects])[0]
