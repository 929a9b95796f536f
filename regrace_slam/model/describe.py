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


def describe(
    objects: Sequence[SubmapObjects], net: RegraceNet, scale: float, batch_size: int = 16
) -> list[SubmapDescriptor]:
    """Global descriptor and per-object features of every submap.

    ``object_features`` are the per-object outputs of the node MLP, the features GeM pools into the
    global descriptor, which the loop detector matches between submaps (mutual nearest neighbours).
    Runs in eval mode on the network's device and dtype; the network's mode is restored after."""
    param = next(net.parameters())
    was_training = net.training
    net.eval()
    out: list[SubmapDescriptor] = []
    try:
        with torch.inference_mode():
            for start in range(0, len(objects), batch_size):
                chunk = objects[start : start + batch_size]
                batch = collate(chunk, scale, net.cfg.points_per_object, dtype=param.dtype).to(param.device)
                glob, nodes = net(batch)
                glob = glob.float().cpu().numpy()
                split = np.cumsum([len(s) for s in chunk])[:-1]
                for s, g, f in zip(chunk, glob, np.split(nodes.float().cpu().numpy(), split), strict=True):
                    out.append(SubmapDescriptor(s.submap_id, g, f))
    finally:
        net.train(was_training)
    return out


class Describer:
    """A trained network bound to its scale: ``describer(objects)`` -> descriptors."""

    def __init__(self, model: TrainedModel, batch_size: int = 16):
        self.model = model
        self.batch_size = batch_size

    def __call__(self, objects: Sequence[SubmapObjects]) -> list[SubmapDescriptor]:
        return describe(objects, self.model.net, self.model.scale, self.batch_size)

    def one(self, objects: SubmapObjects) -> SubmapDescriptor:
        return self([objects])[0]
