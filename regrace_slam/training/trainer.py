"""Metric-learning loop for the REGRACE network, resumable epoch by epoch.

Main stage: Adam on the network and the similarity head, learning rate x0.1 at 50 % and 75 % of the
epochs. Optional refinement stage: the local encoder is frozen (weights and batch-norm statistics) and
the graph network and head train on at ``refine_lr``. Every epoch ends with a checkpoint and the
validation recall on the held-out places. Every random choice of epoch e comes from a generator seeded
with (seed, e), so a resumed run repeats exactly what an uninterrupted one would have done.

Under torch.distributed (``training.distributed``) every process draws the same batches and takes a
slice of each; the first process validates and writes the checkpoints, history and weights.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from regrace_slam.config import Config, ModelConfig
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_path, atomic_write_text
from regrace_slam.model.batching import collate
from regrace_slam.model.describe import describe
from regrace_slam.model.network import RegraceNet, SimilarityHead
from regrace_slam.model.weights import save_weights
from regrace_slam.objects.scale import global_scale
from regrace_slam.training import distributed
from regrace_slam.training.dataset import PlaceSet, epoch_batches, training_queries
from regrace_slam.training.losses import batch_hard_triplet_loss, similarity_bce_loss
from regrace_slam.training.synthetic import rotation_z
from regrace_slam.training.validation import place_recognition_recall

CHECKPOINT_FILE = "checkpoint.pt"
HISTORY_FILE = "history.json"
WEIGHTS_FILE = "regrace_weights.pt"

BatchCallback = Callable[[int, int, float], None]  # (batch index, batches in the epoch, loss)


def lr_milestones(epochs: int) -> list[int]:
    """Epochs after which the main-stage learning rate drops x0.1: at 50 % and 75 % of the run."""
    return sorted({max(1, round(0.5 * epochs)), max(1, round(0.75 * epochs))})


class Trainer:
    def __init__(
        self,
        cfg: Config,
        train: PlaceSet,
        val: PlaceSet | None,
        out_dir: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ):
        self.cfg = cfg
        self.tc = cfg.training
        self.train_set = train
        self.val_set = val
        self.out_dir = Path(out_dir)
        self.device = torch.device(device)
        torch.manual_seed(self.tc.seed)
        self.dtype = dtype  # float64 to check the arithmetic (tests); training runs in float32
        self.net = RegraceNet(cfg.model).to(self.device, dtype)
        self.head = SimilarityHead(cfg.model.descriptor_dim).to(self.device, dtype)
        self.scale: float | None = None
        self.epoch = 0  # epochs completed, both stages
        self.history: list[dict] = []
        self.seconds = 0.0
        self.untrained: dict | None = None
        # The epoch the exported network comes from: the one with the best validation Recall@1.
        self.best_epoch: int | None = None
        self._best_recall = -1.0
        self._best_state: dict | None = None
        self._positives = train.positives(self.tc.positive_m, self.tc.positive_min_gap_s)
        self._optimizer: torch.optim.Optimizer | None = None
        self._scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
        self._stage: str | None = None
        self.rank, self.processes = distributed.world()
        if self.processes > 1:
            if (2 * self.tc.batch_pairs) % self.processes:
                raise InputError(
                    None,
                    f"a batch of {2 * self.tc.batch_pairs} submaps (training.batch_pairs "
                    f"{self.tc.batch_pairs}) does not split over {self.processes} processes",
                )
            distributed.with_sync_batchnorm(self.net)
            distributed.broadcast_parameters(self.net)
            distributed.broadcast_parameters(self.head)

    @property
    def is_main(self) -> bool:
        """The process that validates and writes (the only one without torch.distributed)."""
        return self.rank == 0

    @property
    def total_epochs(self) -> int:
        return self.tc.epochs + self.tc.refine_epochs

    def stage_of(self, epoch: int) -> str:
        return "main" if epoch < self.tc.epochs else "refine"

    # -- optimisation state -------------------------------------------------------------------------

    def _set_stage(self, stage: str) -> None:
        if stage == self._stage:
            return
        if stage == "main":
            params = list(self.net.parameters()) + list(self.head.parameters())
            self._optimizer = torch.optim.Adam(params, lr=self.tc.lr, fused=True)
            self._scheduler = torch.optim.lr_scheduler.MultiStepLR(
                self._optimizer, lr_milestones(self.tc.epochs), gamma=0.1
            )
        else:
            for p in self.net.encoder.parameters():
                p.requires_grad_(False)
            params = [p for p in self.net.parameters() if p.requires_grad] + list(self.head.parameters())
            self._optimizer = torch.optim.Adam(params, lr=self.tc.refine_lr, fused=True)
            self._scheduler = None
        self._stage = stage

    def _train_mode(self) -> None:
        self.net.train()
        self.head.train()
        if self._stage == "refine":
            self.net.encoder.eval()

    # -- checkpoints --------------------------------------------------------------------------------

    def save_checkpoint(self) -> Path:
        path = self.out_dir / CHECKPOINT_FILE
        state = {
            "epoch": self.epoch,
            "stage": self._stage,
            "net": self.net.state_dict(),
            "head": self.head.state_dict(),
            "optimizer": self._optimizer.state_dict() if self._optimizer else None,
            "scheduler": self._scheduler.state_dict() if self._scheduler else None,
            "scale": self.scale,
            "history": self.history,
            "untrained": self.untrained,
            "seconds": self.seconds,
            "best_epoch": self.best_epoch,
            "best_recall": self._best_recall,
            "best_state": self._best_state,
            "model_config": self.cfg.model.model_dump(mode="json"),
            "training_config": self.tc.model_dump(mode="json"),
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
        return path

    def load_checkpoint(self) -> bool:
        """Restore the last checkpoint in the output folder; False when there is none."""
        path = self.out_dir / CHECKPOINT_FILE
        if not path.is_file():
            return False
        try:
            state = torch.load(path, map_location=self.device, weights_only=False)
        except Exception as err:  # a truncated or foreign file
            raise InputError(path, f"unreadable checkpoint ({type(err).__name__}: {err})") from None
        saved = ModelConfig.model_validate(state["model_config"])
        if saved.model_dump(exclude={"weights"}) != self.cfg.model.model_dump(exclude={"weights"}):
            raise InputError(path, "checkpoint was trained with another model configuration")
        self.net.load_state_dict(state["net"])
        self.head.load_state_dict(state["head"])
        self.epoch, self.scale = int(state["epoch"]), state["scale"]
        self.history, self.untrained = list(state["history"]), state["untrained"]
        self.seconds = float(state["seconds"])
        self.best_epoch, self._best_state = state.get("best_epoch"), state.get("best_state")
        self._best_recall = float(state.get("best_recall", -1.0))
        if state["stage"] is not None:
            self._set_stage(state["stage"])
            self._optimizer.load_state_dict(state["optimizer"])
            if self._scheduler is not None and state["scheduler"] is not None:
                self._scheduler.load_state_dict(state["scheduler"])
        return True

    # -- one epoch ----------------------------------------------------------------------------------

    def train_step(self, idx: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
        """One optimiser step on the batch ``idx``; under torch.distributed this process encodes its
        slice, and the loss is computed on every process's descriptors (``distributed``)."""
        mine = distributed.local_slice(len(idx))
        objs = [self.train_set.objects(k) for k in idx[mine]]
        rotations = None
        if self.tc.rotation_augmentation:  # drawn for the whole batch: every process draws the same
            rotations = [rotation_z(a) for a in rng.uniform(0.0, 2 * math.pi, len(idx))][mine]
        batch = collate(objs, self.scale, self.cfg.model.points_per_object, rotations)
        desc = distributed.gather(self.net(batch.to(self.device, self.dtype))[0])
        positive, negative, same = (
            torch.from_numpy(m).to(self.device)
            for m in self.train_set.relations(idx, self.tc.positive_m, self.tc.negative_m)
        )
        triplet, active = batch_hard_triplet_loss(
            desc, positive, negative, self.tc.margin, self.tc.triplet_swap
        )
        bce = similarity_bce_loss(self.head, desc, same)
        loss = triplet + bce
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"training loss is {loss.item()} (triplet {triplet.item()}, bce {bce.item()})"
            )
        self._optimizer.zero_grad(set_to_none=True)
        loss.backward()
        distributed.average_gradients([p for group in self._optimizer.param_groups for p in group["params"]])
        self._optimizer.step()
        return {"loss": loss.item(), "triplet": triplet.item(), "bce": bce.item(), "active": active}

    def validate(self) -> dict[str, float] | None:
        if self.val_set is None or not self.is_main:
            return None
        objs = [self.val_set.objects(k) for k in range(len(self.val_set))]
        desc = describe(objs, self.net, self.scale, self.tc.validation_batch_submaps)
        return place_recognition_recall(
            np.stack([d.global_descriptor for d in desc]),
            self.val_set.positions,
            self.val_set.timestamps,
            self.tc.positive_m,
            self.cfg.loops.time_exclusion_s,
        )

    def run_epoch(self, on_batch: BatchCallback | None = None) -> dict:
        epoch = self.epoch
        self._set_stage(self.stage_of(epoch))
        self._train_mode()
        rng = np.random.default_rng([self.tc.seed, epoch])
        usable = np.array([len(self.train_set.objects(k)) >= 2 for k in range(len(self.train_set))])
        queries = training_queries(self.train_set, self._positives)
        batches = epoch_batches(
            queries, self._positives, usable, self.tc.batch_pairs, rng, self.tc.max_batches_per_epoch
        )
        if not batches:
            raise InputError(None, "no training batch: too few submaps with a positive within positive_m")
        start = time.perf_counter()
        sums = {"loss": 0.0, "triplet": 0.0, "bce": 0.0, "active": 0.0}
        for b, idx in enumerate(batches):
            step = self.train_step(idx, rng)
            for key in sums:
                sums[key] += step[key]
            if on_batch:
                on_batch(b, len(batches), step["loss"])
        lr = self._optimizer.param_groups[0]["lr"]  # the rate this epoch trained at
        if self._scheduler is not None:
            self._scheduler.step()
        train_seconds = time.perf_counter() - start
        val = self.validate()
        self.epoch += 1
        recall = (val or {}).get("recall@1")
        if val is None or (recall is not None and np.isfinite(recall) and recall > self._best_recall):
            self.best_epoch, self._best_recall = self.epoch, float(recall or 0.0)
            self._best_state = {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()}
        self.seconds += time.perf_counter() - start
        log = {
            "epoch": self.epoch,
            "stage": self._stage,
            "batches": len(batches),
            **{k: v / len(batches) for k, v in sums.items()},
            "lr": lr,
            "train_seconds": train_seconds,
            "validation": val,
        }
        self.history.append(log)
        if self.is_main:
            self.save_checkpoint()
            atomic_write_text(
                self.out_dir / HISTORY_FILE, _json({"untrained": self.untrained, "epochs": self.history})
            )
        return log

    # -- the whole run ------------------------------------------------------------------------------

    def fit(
        self,
        resume: bool = False,
        on_batch: BatchCallback | None = None,
        on_epoch: Callable[[dict], None] | None = None,
    ) -> list[dict]:
        """Train to ``epochs + refine_epochs`` (continuing from the checkpoint when ``resume``)."""
        if not (resume and self.load_checkpoint()):
            self.scale = global_scale(self.train_set.objects(k) for k in range(len(self.train_set)))
            self.untrained = self.validate()
        while self.epoch < self.total_epochs:
            log = self.run_epoch(on_batch)
            if on_epoch:
                on_epoch(log)
        return self.history

    def export(self, path: str | Path | None = None, metadata: dict | None = None) -> Path:
        """Inference weights (network + scale + model config; no head, no optimizer) of the epoch with
        the best validation Recall@1 (``best_epoch``; the last epoch without validation)."""
        path = Path(path) if path else self.out_dir / WEIGHTS_FILE
        net = self.net
        if self._best_state is not None:
            net = RegraceNet(self.cfg.model)
            net.load_state_dict(self._best_state)
        save_weights(path, net, self.scale, metadata)
        return path


def _json(obj: object) -> str:
    import json

    return json.dumps(obj, indent=2, default=float) + "\n"
