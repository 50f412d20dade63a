"""Training the novice: Adam + MSE, a validation split by step blocks, early stopping, warm start.

The loop is written out top to bottom (nanoGPT style). A batch is a sorted set of row
indices: the memory-mapped frames are read in file order, converted to a tensor without a
copy, and normalised inside the model. How ensemble members train is a detail chosen per
device: one after another on a CPU (measured faster there), all together as one stacked
network on a GPU (``TrainConfig.member_path`` overrides).

After the steering members, the optional SafeDAgger classifier learns, from the same set,
whether the trained ensemble's squared error on a frame exceeds tau.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

import rgdagger
from rgdagger.config.train import TrainConfig
from rgdagger.errors import CheckpointError, DataError
from rgdagger.train.checkpoint import Checkpoint
from rgdagger.train.data import Split, TrainingSet, member_rows, split_by_blocks
from rgdagger.train.ensemble import StackedNet, stack_states
from rgdagger.train.model import PARAM_NAMES, PilotNet, parameter_count

log = logging.getLogger(__name__)

EVAL_BATCH = 256
STEER_STREAM, SAFETY_STREAM = 0, 1
"""Seed streams: SeedSequence([seed, stream, member]) seeds each network's init and dropout."""


# --- device and threads --------------------------------------------------------------------


def resolve_device(name: str) -> torch.device:
    """'auto' -> the GPU when one is present, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DataError(f"train.device={name!r} but no CUDA device is available")
    return torch.device(name)


def configure_threads(threads: int) -> int:
    """torch CPU threads: ``threads`` or one per core this process may use."""
    if threads:
        n = threads
    elif hasattr(os, "sched_getaffinity"):
        n = len(os.sched_getaffinity(0))
    else:
        n = os.cpu_count() or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def choose_member_path(cfg: TrainConfig, device: torch.device) -> str:
    """Sequential members on a CPU, one stacked network on a GPU, unless configured."""
    if cfg.members == 1:
        return "sequential"
    if cfg.member_path != "auto":
        return cfg.member_path
    return "batched" if device.type == "cuda" else "sequential"


def seed_torch(seed: int, stream: int, member: int) -> np.random.Generator:
    """Seed torch (init and dropout) for one network; return its batch-order generator."""
    ss = np.random.SeedSequence([seed, stream, member])
    torch.manual_seed(int(ss.generate_state(1)[0]))
    return np.random.default_rng(ss.spawn(1)[0])


# --- batches -------------------------------------------------------------------------------


class BatchReader:
    """Sorted row indices -> (frames uint8, targets float32) tensors on the device."""

    def __init__(self, frames: np.ndarray, targets: np.ndarray, device: torch.device) -> None:
        self.frames = frames
        self.targets = torch.from_numpy(np.array(targets, dtype=np.float32))  # own, writable copy
        self.device = device
        self.pin = device.type == "cuda"

    def get(self, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.from_numpy(self.frames[rows])  # fancy index of a memmap: one copy, file order
        y = self.targets[torch.from_numpy(rows)]
        if self.device.type != "cpu":
            x = x.pin_memory().to(self.device, non_blocking=True)
            y = y.to(self.device, non_blocking=True)
        return x, y


def augment_batch(
    x: torch.Tensor, y: torch.Tensor, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Brightness, a shadow band, horizontal flip (steering negated), small shifts."""
    b, _h, w, _c = x.shape
    dev = x.device
    u = torch.rand((b, 5), generator=gen).to(dev)
    flip = u[:, 0] < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(2), x)
    y = torch.where(flip, -y, y)
    xf = x.float() * (0.7 + 0.6 * u[:, 1])[:, None, None, None]
    cols = torch.arange(w, device=dev)[None, :]
    c0 = (u[:, 2] * w)[:, None]
    band = (cols >= c0) & (cols < c0 + w * 0.3) & (u[:, 3] < 0.5)[:, None]  # (B, W)
    xf = torch.where(band[:, None, :, None], xf * 0.6, xf)
    shift = int(torch.randint(-8, 9, (1,), generator=gen))  # edge columns repeat, no wrap
    xf = xf[:, :, (torch.arange(w, device=dev) - shift).clamp_(0, w - 1)]
    return xf.clamp_(0, 255).to(torch.uint8), y


# --- losses and evaluation -----------------------------------------------------------------


def steer_loss(raw: torch.Tensor, y: torch.Tensor, pos_weight: torch.Tensor | None) -> torch.Tensor:
    return F.mse_loss(torch.tanh(raw), y)


def safety_loss(
    raw: torch.Tensor, y: torch.Tensor, pos_weight: torch.Tensor | None
) -> torch.Tensor:
    return F.binary_cross_entropy_with_logits(raw, y, pos_weight=pos_weight)


LOSSES = {"mse": steer_loss, "bce": safety_loss}


@torch.no_grad()
def predict_raw(net: torch.nn.Module, reader: BatchReader, rows: np.ndarray) -> torch.Tensor:
    """Pre-activations of ``net`` on ``rows`` in eval mode: (B,) or (M, B)."""
    was_training = net.training
    net.eval()
    outs = [net(reader.get(rows[i : i + EVAL_BATCH])[0]) for i in range(0, len(rows), EVAL_BATCH)]
    net.train(was_training)
    return torch.cat(outs, dim=-1)


def eval_loss(
    net: torch.nn.Module,
    reader: BatchReader,
    rows: np.ndarray,
    loss: str,
    pos_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean loss over ``rows``: a scalar for a PilotNet, (M,) for a StackedNet."""
    raw = predict_raw(net, reader, rows)
    y = reader.targets[torch.from_numpy(rows)].to(raw.device)
    fn = LOSSES[loss]
    if raw.dim() == 1:
        return fn(raw, y, pos_weight)
    return torch.stack([fn(r, y, pos_weight) for r in raw])


@dataclass
class History:
    """Loss per epoch of one network and the epoch kept."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = -1
    best_val_loss: float | None = None
    samples: int = 0
    seconds: float = 0.0


class EarlyStop:
    """Best validation loss so far and the epochs since it improved."""

    def __init__(self, patience: int) -> None:
        self.patience = patience
        self.best = math.inf
        self.since = 0

    def update(self, val: float) -> tuple[bool, bool]:
        """-> (improved, stop)."""
        if val < self.best:
            self.best, self.since = val, 0
            return True, False
        self.since += 1
        return False, self.since > self.patience


def _clone_state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


# --- the loops -----------------------------------------------------------------------------


def fit_network(
    net: PilotNet,
    reader: BatchReader,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    cfg: TrainConfig,
    rng: np.random.Generator,
    epochs: int,
    loss: str = "mse",
    pos_weight: torch.Tensor | None = None,
    desc: str = "train",
) -> History:
    """Train one network in place; it ends with its best-validation weights."""
    hist = History()
    loss_fn = LOSSES[loss]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    stop = EarlyStop(cfg.patience)
    best = _clone_state(net)
    bs = cfg.batch_size
    steps = math.ceil(len(train_rows) / bs)
    bar = tqdm(
        total=epochs * steps,
        desc=desc,
        disable=None if cfg.progress else True,
        leave=False,
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(train_rows)
        total = torch.zeros((), device=reader.device)
        for i in range(steps):
            rows = np.sort(order[i * bs : (i + 1) * bs])
            x, y = reader.get(rows)
            if cfg.augment and loss == "mse":
                x, y = augment_batch(x, y, gen)
            batch_loss = loss_fn(net(x), y, pos_weight)
            opt.zero_grad(set_to_none=True)
            batch_loss.backward()
            opt.step()
            total += batch_loss.detach() * len(rows)
            if i % 10 == 0:
                bar.set_postfix(loss=f"{batch_loss.item():.4f}", refresh=False)
            bar.update(1)
        hist.samples += len(order)
        hist.train_loss.append(float(total) / len(order))
        if len(val_rows):
            val = float(eval_loss(net, reader, val_rows, loss, pos_weight))
            hist.val_loss.append(val)
            bar.set_postfix(loss=f"{hist.train_loss[-1]:.4f}", val=f"{val:.4f}")
            improved, done = stop.update(val)
            if improved:
                best, hist.best_epoch, hist.best_val_loss = _clone_state(net), epoch, val
            if done:
                break
        else:  # nothing held out: keep the last epoch
            best, hist.best_epoch = _clone_state(net), epoch
    bar.close()
    hist.seconds = time.perf_counter() - t0
    net.load_state_dict(best)
    net.eval()
    return hist


def fit_stacked(
    net: StackedNet,
    reader: BatchReader,
    rows_per_member: list[np.ndarray],
    val_rows: np.ndarray,
    cfg: TrainConfig,
    rngs: list[np.random.Generator],
    epochs: int,
) -> list[History]:
    """Train all members together (one stacked network, each member on its own batches).

    Adam is elementwise, so this equals training the members apart, up to dropout draws.
    """
    m = net.members
    hists = [History() for _ in range(m)]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    stops = [EarlyStop(cfg.patience) for _ in range(m)]
    for g in rngs:  # same draws as fit_network (its augmentation seed), so batches match
        g.integers(2**62)
    best = net.stacked_state()
    bs = cfg.batch_size
    steps = math.ceil(max(len(r) for r in rows_per_member) / bs)
    bar = tqdm(
        total=epochs * steps,
        desc=f"{m} members (batched)",
        disable=None if cfg.progress else True,
        leave=False,
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        orders = [
            np.resize(g.permutation(r), steps * bs)
            for g, r in zip(rngs, rows_per_member, strict=True)
        ]
        total = torch.zeros(m, device=reader.device)
        for i in range(steps):
            rows = np.concatenate([np.sort(o[i * bs : (i + 1) * bs]) for o in orders])
            x, y = reader.get(rows)
            x, y = x.view(m, bs, *x.shape[1:]), y.view(m, bs)
            per_member = ((torch.tanh(net.forward_members(x)) - y) ** 2).mean(1)
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            opt.step()
            total += per_member.detach()
            if i % 10 == 0:
                bar.set_postfix(loss=f"{per_member.mean().item():.4f}", refresh=False)
            bar.update(1)
        train = (total / steps).tolist()
        vals = eval_loss(net, reader, val_rows, "mse").tolist() if len(val_rows) else [None] * m
        snapshot = None
        done = []
        for k in range(m):
            h = hists[k]
            h.samples += steps * bs
            h.train_loss.append(train[k])
            if vals[k] is None:
                improved, finished = True, False
            else:
                h.val_loss.append(vals[k])
                improved, finished = stops[k].update(vals[k])
            if improved:
                snapshot = snapshot or net.stacked_state()
                for name in PARAM_NAMES:
                    best[name][k] = snapshot[name][k]
                h.best_epoch, h.best_val_loss = epoch, vals[k]
            done.append(finished or stops[k].since > cfg.patience)
        if all(done):
            break
    bar.close()
    seconds = time.perf_counter() - t0
    for h in hists:
        h.seconds = seconds
    net.load_stacked(best)
    net.eval()
    return hists


# --- the whole job -------------------------------------------------------------------------


@dataclass
class TrainResult:
    checkpoint: Checkpoint
    metrics: dict[str, Any]


def _init_members(init: Checkpoint | None, members: int) -> list[dict[str, torch.Tensor]] | None:
    if init is None:
        return None
    if init.members not in (1, members):
        raise CheckpointError(
            f"--init checkpoint has {init.members} members; cannot warm-start {members} "
            "(use a checkpoint with 1 or the same number of members)"
        )
    return [
        {k: v[0 if init.members == 1 else i] for k, v in init.steer.items()} for i in range(members)
    ]


def train_novice(
    data: TrainingSet,
    cfg: TrainConfig,
    seed: int = 0,
    tau: float = 0.8,
    init: Checkpoint | None = None,
    config: dict[str, Any] | None = None,
) -> TrainResult:
    """Train ``cfg.members`` steering networks (and the safety classifier if configured)."""
    device = resolve_device(cfg.device)
    threads = configure_threads(cfg.threads)
    path = choose_member_path(cfg, device)
    split: Split = split_by_blocks(
        data.track_ids, data.steps, data.row_iterations, cfg.val_fraction, seed,
        cfg.val_block_steps,
    )  # fmt: skip
    if len(split.train) == 0:
        raise DataError(f"{data.root}: no training frames left after the validation split")
    rows = member_rows(split.train, data.parts, data.bootstrap_members, cfg.members)
    warm = _init_members(init, cfg.members)
    if warm and cfg.warm_epochs:
        cfg = replace(cfg, epochs=cfg.warm_epochs)
    reader = BatchReader(data.frames, data.labels, device)
    log.info(
        "training %d member(s) on %d frames (%d val, split by %s), %s path on %s, %d threads",
        cfg.members,
        len(split.train),
        len(split.val),
        split.by,
        path,
        device,
        threads,
    )

    def fresh(stream: int, member: int, state: dict[str, torch.Tensor] | None):
        rng = seed_torch(seed, stream, member)
        net = PilotNet()
        if state is not None:
            net.load_state_dict(state)
        if cfg.channels_last:
            net = net.to(memory_format=torch.channels_last)
        return net.to(device), rng

    t0 = time.perf_counter()
    if path == "sequential":
        states, hists = [], []
        for m in range(cfg.members):
            net, rng = fresh(STEER_STREAM, m, warm[m] if warm else None)
            hists.append(
                fit_network(
                    net,
                    reader,
                    rows[m],
                    split.val,
                    cfg,
                    rng,
                    cfg.epochs,
                    desc=f"member {m + 1}/{cfg.members}",
                )
            )
            states.append(net.state_dict())
        steer = stack_states(states)
    else:
        inits, rngs = [], []
        for m in range(cfg.members):
            net, rng = fresh(STEER_STREAM, m, warm[m] if warm else None)
            inits.append(net.state_dict())
            rngs.append(rng)
        stacked = StackedNet.from_stacked(stack_states(inits))
        if cfg.channels_last:
            stacked = stacked.to(memory_format=torch.channels_last)
        stacked = stacked.to(device)
        hists = fit_stacked(stacked, reader, rows, split.val, cfg, rngs, cfg.epochs)
        steer = stacked.stacked_state()
    seconds = time.perf_counter() - t0

    ensemble = StackedNet.from_stacked(steer).to(device)
    all_rows = np.arange(len(data))
    mean = torch.tanh(predict_raw(ensemble, reader, all_rows)).mean(0).cpu()
    sq_err = (mean - reader.targets) ** 2
    metrics: dict[str, Any] = {
        "member_path": path,
        "device": str(device),
        "threads": threads,
        "seconds": seconds,
        "member_samples_per_second": sum(h.samples for h in hists) / max(seconds, 1e-9),
        "split": {
            "by": split.by,
            "train": len(split.train),
            "val": len(split.val),
            "val_groups": list(split.val_groups),
        },
        "members": [asdict(h) for h in hists],
        "ensemble_train_mse": float(sq_err[split.train].mean()),
        "ensemble_val_mse": float(sq_err[split.val].mean()) if len(split.val) else None,
    }

    safety = None
    if cfg.safety_head:
        unsafe = (sq_err > tau).float().numpy()
        pos = float(unsafe[split.train].sum())
        neg = len(split.train) - pos
        pos_weight = torch.tensor(min(neg / pos, 100.0) if pos else 1.0, device=device)
        if pos == 0:
            log.warning(
                "safety head: no training frame has error² > tau=%s; it will learn 'safe'", tau
            )
        warm_safety = (
            None
            if init is None or init.safety is None
            else {k: v[0] for k, v in init.safety.items()}
        )
        net, rng = fresh(SAFETY_STREAM, 0, warm_safety)
        safety_reader = BatchReader(data.frames, unsafe, device)
        sh = fit_network(
            net,
            safety_reader,
            split.train,
            split.val,
            cfg,
            rng,
            cfg.safety_epochs,
            loss="bce",
            pos_weight=pos_weight,
            desc="safety",
        )
        safety = stack_states([net.state_dict()])
        p = torch.sigmoid(predict_raw(net, safety_reader, all_rows)).cpu().numpy()
        predicted = p > 0.5
        metrics["safety"] = {
            "tau": tau,
            "train_unsafe_fraction": pos / max(len(split.train), 1),
            "val_unsafe_fraction": float(unsafe[split.val].mean()) if len(split.val) else None,
            "pos_weight": float(pos_weight),
            "history": asdict(sh),
            "val_accuracy": float((predicted[split.val] == (unsafe[split.val] > 0.5)).mean())
            if len(split.val)
            else None,
        }

    per = parameter_count(PilotNet())
    card = {
        "rgdagger_version": rgdagger.__version__,
        "architecture": "pilotnet-fig3.3",
        "kind": "trained",
        "seed": seed,
        "tau": tau,
        "config": config if config is not None else {"train": asdict(cfg)},
        "dataset": {
            "path": str(data.root),
            "fingerprint": data.fingerprint,
            "n": len(data),
            "version": data.info.get("version"),
        },
        "init": None if init is None else {"weights_sha256": init.card.get("weights_sha256")},
        "parameter_count": {"member": per, "total": per * (cfg.members + int(safety is not None))},
        "metrics": metrics,
    }
    return TrainResult(Checkpoint(steer=steer, safety=safety, card=card), metrics)
