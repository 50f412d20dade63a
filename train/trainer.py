"""Training the novice: Adam + MSE, a validation split by step blocks, early stopping, warm start.

One loop (``fit``, written out top to bottom, nanoGPT style) trains every network: a
``StackedNet`` of M members, each on its own batches, with the loss and the augmentation in
one place each. One network is M = 1, and so is the safety classifier. A batch is a sorted
set of row indices: the memory-mapped frames are read in file order, converted to a tensor
without a copy, and normalised inside the model. How ensemble members train is a detail
chosen per device: one after another (M = 1 each) on a CPU (measured faster there), all
together (M members) on a GPU (``TrainConfig.member_path`` overrides).

After the steering members, the optional SafeDAgger classifier learns, from the same set,
whether the trained ensemble's squared error on a frame exceeds tau.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

from rgdagger.config.train import TrainConfig
from rgdagger.errors import CheckpointError, DataError
from rgdagger.threads import Threads, apply_threads, process_threads
from rgdagger.train.checkpoint import Checkpoint, new_checkpoint
from rgdagger.train.data import Split, TrainingSet, member_rows, split_by_blocks
from rgdagger.train.ensemble import StackedNet, stack_states
from rgdagger.train.model import PARAM_NAMES, PilotNet

log = logging.getLogger(__name__)

EVAL_BATCH = 256
TRAIN_MSE_ROWS = 4096
"""At most this many training frames (evenly spaced) give the card's ensemble train MSE: on
the thesis's late sets (21,000 frames) every frame took a ten-member ensemble 100 s."""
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


def configure_threads(threads: int) -> Threads:
    """torch CPU threads by the one rule (:mod:`rgdagger.threads`): ``threads`` when set,
    else the executor's slot, else the cores shared among make's jobs, else every core."""
    return apply_threads(process_threads(threads))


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


def init_net(
    seed: int,
    stream: int,
    members: Sequence[int],
    cfg: TrainConfig,
    device: torch.device,
    warm: Sequence[dict[str, torch.Tensor]] | None = None,
) -> tuple[StackedNet, list[np.random.Generator]]:
    """A stacked network of the given members, each seeded (PyTorch's default init, or
    ``warm[k]``'s weights), and their batch-order generators. Torch's generator is left in
    the last member's stream, which the training's dropout draws continue."""
    states, rngs = [], []
    for k, member in enumerate(members):
        rngs.append(seed_torch(seed, stream, member))
        net = PilotNet()  # drawn when warm-started too: the same dropout draws either way
        if warm is not None:
            net.load_state_dict(warm[k])
        states.append(net.state_dict())
    stacked = StackedNet.from_stacked(stack_states(states))
    if cfg.channels_last:
        stacked = stacked.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # stubs omit it
    return stacked.to(device), rngs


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


def member_batch(
    reader: BatchReader, rows: np.ndarray, gens: Sequence[torch.Generator] | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, B) row indices -> frames (M, B, 66, 200, 3) and targets (M, B): one batch per
    member, each read in file order and, when ``gens`` are given, augmented with member m's
    generator (the one place a training batch is augmented)."""
    m, b = rows.shape
    x, y = reader.get(np.sort(rows, axis=1).reshape(-1))
    x, y = x.view(m, b, *x.shape[1:]), y.view(m, b)
    if gens is None:
        return x, y
    pairs = [augment_batch(xk, yk, g) for xk, yk, g in zip(x, y, gens, strict=True)]
    return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])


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
    """MSE of the steering tanh(raw) per member: (M, B) -> (M,)."""
    return F.mse_loss(torch.tanh(raw), y, reduction="none").mean(-1)


def safety_loss(
    raw: torch.Tensor, y: torch.Tensor, pos_weight: torch.Tensor | None
) -> torch.Tensor:
    """Binary cross-entropy of the logit raw per member: (M, B) -> (M,)."""
    return F.binary_cross_entropy_with_logits(raw, y, pos_weight=pos_weight, reduction="none").mean(
        -1
    )


LOSSES = {"mse": steer_loss, "bce": safety_loss}


def augments(cfg: TrainConfig, loss: str) -> bool:
    """Whether training batches are augmented: with ``train.augment``, for steering only (a
    flipped frame's steering is the negated label; the safety label, whether the ensemble's
    error on that exact frame exceeds tau, has no such rule)."""
    return cfg.augment and loss == "mse"


def mse_sample(rows: np.ndarray, limit: int) -> np.ndarray:
    """``rows`` itself when it has at most ``limit``; else ``limit`` of them evenly spaced,
    first and last included (no draw: the same set gives the same sample)."""
    if len(rows) <= limit:
        return rows
    return rows[np.linspace(0, len(rows) - 1, limit).round().astype(np.int64)]


@torch.no_grad()
def predict_raw(net: StackedNet, reader: BatchReader, rows: np.ndarray) -> torch.Tensor:
    """Pre-activations (M, B) of every member on ``rows``, in eval mode."""
    was_training = net.training
    net.eval()
    outs = [net(reader.get(rows[i : i + EVAL_BATCH])[0]) for i in range(0, len(rows), EVAL_BATCH)]
    net.train(was_training)
    return torch.cat(outs, dim=-1)


def eval_loss(
    net: StackedNet,
    reader: BatchReader,
    rows: np.ndarray,
    loss: str,
    pos_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean loss of every member over ``rows``: (M,)."""
    raw = predict_raw(net, reader, rows)
    y = reader.targets[torch.from_numpy(rows)].to(raw.device)
    return LOSSES[loss](raw, y.expand_as(raw), pos_weight)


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


class Keeper:
    """Each member's history, early stopping and best weights.

    A member whose patience has run out records no more epochs and keeps its best weights, as
    if it had trained alone; the others go on. Without validation rows the last epoch is kept.
    """

    def __init__(self, net: StackedNet, patience: int) -> None:
        self.hists = [History() for _ in range(net.members)]
        self.stops = [EarlyStop(patience) for _ in range(net.members)]
        self.active = [True] * net.members
        self.best = net.stacked_state()

    def record(
        self, net: StackedNet, epoch: int, samples: int, train: list[float], val: list[float] | None
    ) -> bool:
        """Book one epoch of every active member; -> whether every member has stopped."""
        snapshot = None
        for k in (k for k, on in enumerate(self.active) if on):
            h = self.hists[k]
            h.samples += samples
            h.train_loss.append(train[k])
            improved, stop = True, False
            if val is not None:
                h.val_loss.append(val[k])
                improved, stop = self.stops[k].update(val[k])
            if improved:
                snapshot = snapshot or net.stacked_state()
                for name in PARAM_NAMES:
                    self.best[name][k] = snapshot[name][k]
                h.best_epoch, h.best_val_loss = epoch, None if val is None else val[k]
            self.active[k] = not stop
        return not any(self.active)


def progress_bar(total: int, desc: str, cfg: TrainConfig) -> tqdm:
    return tqdm(
        total=total,
        desc=desc,
        disable=None if cfg.progress else True,
        leave=False,
        dynamic_ncols=True,
    )


# --- the loop ------------------------------------------------------------------------------


def fit(
    net: StackedNet,
    reader: BatchReader,
    rows: Sequence[np.ndarray],
    val_rows: np.ndarray,
    cfg: TrainConfig,
    rngs: Sequence[np.random.Generator],
    epochs: int,
    loss: str = "mse",
    pos_weight: torch.Tensor | None = None,
    desc: str = "train",
) -> list[History]:
    """Train every member of ``net`` in place (member m on ``rows[m]``, its batch order from
    ``rngs[m]``); each ends with its best-validation weights.

    A step trains every member on a batch of its own with the sum of their losses: Adam is
    elementwise, so this equals training the members apart, up to dropout draws. Every epoch
    each member sees the longest member's row count (a shorter one repeats its order from
    its start).
    """
    m = net.members
    if len(rows) != m or len(rngs) != m:
        raise ValueError(f"{m} members, {len(rows)} row sets, {len(rngs)} generators")
    # each member's augmentation seed, drawn even when off: the batch order is the same either way
    seeds = [int(g.integers(2**62)) for g in rngs]
    gens = [torch.Generator().manual_seed(s) for s in seeds] if augments(cfg, loss) else None
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    keeper = Keeper(net, cfg.patience)
    bs, n = cfg.batch_size, max(len(r) for r in rows)
    steps = math.ceil(n / bs)
    bar = progress_bar(epochs * steps, desc, cfg)
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        orders = np.stack([np.resize(g.permutation(r), n) for g, r in zip(rngs, rows, strict=True)])
        total = torch.zeros(m, device=reader.device)
        for i in range(steps):
            x, y = member_batch(reader, orders[:, i * bs : (i + 1) * bs], gens)
            per_member = LOSSES[loss](net.forward_members(x), y, pos_weight)
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            opt.step()
            total += per_member.detach() * y.shape[1]
            if i % 10 == 0:
                bar.set_postfix(loss=f"{per_member.mean().item():.4f}", refresh=False)
            bar.update(1)
        train = (total / n).tolist()
        val = eval_loss(net, reader, val_rows, loss, pos_weight).tolist() if len(val_rows) else None
        _check_finite(desc, epoch, train, val)
        if val is not None:
            bar.set_postfix(loss=f"{np.mean(train):.4f}", val=f"{np.mean(val):.4f}")
        if keeper.record(net, epoch, n, train, val):
            break
    bar.close()
    seconds = time.perf_counter() - t0
    for h in keeper.hists:
        h.seconds = seconds
    net.load_stacked(keeper.best)
    net.eval()
    return keeper.hists


def _check_finite(desc: str, epoch: int, train: list[float], val: list[float] | None) -> None:
    """Stop training on a non-finite loss (DataError): NaN weights would be saved as a
    checkpoint that drives nothing, with exit status 0."""
    for what, losses in (("training", train), ("validation", val or [])):
        bad = [m for m, v in enumerate(losses) if not math.isfinite(v)]
        if bad:
            raise DataError(
                f"{desc}: the {what} loss of member(s) {bad} is {losses[bad[0]]} at epoch "
                f"{epoch + 1}: training diverged or its input holds NaN/inf (the initial "
                f"weights, the frames or the labels); no checkpoint written"
            )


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
            f"--warm-start checkpoint has {init.members} members; cannot warm-start {members} "
            "(use a checkpoint with 1 or the same number of members)"
        )
    return [
        {k: v[0 if init.members == 1 else i] for k, v in init.steer.items()} for i in range(members)
    ]


def train_steering(
    reader: BatchReader,
    rows: list[np.ndarray],
    val_rows: np.ndarray,
    cfg: TrainConfig,
    seed: int,
    warm: list[dict[str, torch.Tensor]] | None,
    path: str,
    device: torch.device,
    only: int | None = None,
) -> tuple[dict[str, torch.Tensor], list[History]]:
    """The steering members by ``path``: one stacked network of all of them ('batched'), or
    one member after another ('sequential'); ``only``: member ``only`` alone, exactly as the
    sequential path trains it (the plan's per-member tasks); -> their stacked state and
    histories."""
    if path == "batched" and only is None:
        net, rngs = init_net(seed, STEER_STREAM, range(cfg.members), cfg, device, warm)
        desc = f"{cfg.members} members (batched)"
        hists = fit(net, reader, rows, val_rows, cfg, rngs, cfg.epochs, desc=desc)
        return net.stacked_state(), hists
    states, hists = [], []
    for m in range(cfg.members) if only is None else (only,):
        member_warm = None if warm is None else [warm[m]]
        net, rngs = init_net(seed, STEER_STREAM, [m], cfg, device, member_warm)
        desc = f"member {m + 1}/{cfg.members}"
        hists += fit(net, reader, rows[m : m + 1], val_rows, cfg, rngs, cfg.epochs, desc=desc)
        states.append(net.stacked_state())
    return {k: torch.cat([s[k] for s in states]) for k in PARAM_NAMES}, hists


def train_safety(
    data: TrainingSet,
    split: Split,
    sq_err: torch.Tensor,
    cfg: TrainConfig,
    seed: int,
    tau: float,
    init: Checkpoint | None,
    device: torch.device,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The SafeDAgger classifier on whether the ensemble's ``sq_err`` of a frame exceeds tau;
    -> its stacked state (one member) and metrics."""
    unsafe = (sq_err > tau).float().numpy()
    pos = float(unsafe[split.train].sum())
    neg = len(split.train) - pos
    pos_weight = torch.tensor(min(neg / pos, 100.0) if pos else 1.0, device=device)
    if pos == 0:
        log.warning("safety head: no training frame has error² > tau=%s; it will learn 'safe'", tau)
    warm = (
        None if init is None or init.safety is None else [{k: v[0] for k, v in init.safety.items()}]
    )
    net, rngs = init_net(seed, SAFETY_STREAM, [0], cfg, device, warm)
    reader = BatchReader(data.frames, unsafe, device)
    (hist,) = fit(
        net, reader, [split.train], split.val, cfg, rngs, cfg.safety_epochs,
        loss="bce", pos_weight=pos_weight, desc="safety",
    )  # fmt: skip
    p = torch.sigmoid(predict_raw(net, reader, np.arange(len(data)))[0]).cpu().numpy()
    val_true = unsafe[split.val] > 0.5
    metrics = {
        "tau": tau,
        "train_unsafe_fraction": pos / max(len(split.train), 1),
        "val_unsafe_fraction": float(unsafe[split.val].mean()) if len(split.val) else None,
        "pos_weight": float(pos_weight),
        "history": asdict(hist),
        "val_accuracy": float(((p[split.val] > 0.5) == val_true).mean())
        if len(split.val)
        else None,
    }
    return net.stacked_state(), metrics


def train_novice(
    data: TrainingSet,
    cfg: TrainConfig,
    seed: int = 0,
    tau: float = 0.8,
    init: Checkpoint | None = None,
    config: dict[str, Any] | None = None,
    member: int | None = None,
) -> TrainResult:
    """Train ``cfg.members`` steering networks (and the safety classifier if configured).

    ``member``: train only that member of the ``cfg.members`` ensemble, a checkpoint of kind
    'member' that :func:`merge_members` stacks with its siblings into the very checkpoint
    (same weights) one process training them all one after another would write."""
    device = resolve_device(cfg.device)
    threads = configure_threads(cfg.threads)
    if member is not None:
        _check_member(member, cfg)
    path = "member" if member is not None else choose_member_path(cfg, device)
    split = _split(data, cfg, seed)
    rows = member_rows(split.train, data.parts, data.bootstrap_members, cfg.members)
    warm = _init_members(init, cfg.members)
    if warm and cfg.warm_epochs:
        cfg = replace(cfg, epochs=cfg.warm_epochs)
    reader = BatchReader(data.frames, data.labels, device)
    what = (
        f"member {member + 1} of {cfg.members}"
        if member is not None
        else f"{cfg.members} member(s)"
    )
    log.info(
        "training %s on %d frames (%d val, split by %s), %s path on %s, %s threads",
        what, len(split.train), len(split.val), split.by, path, device, threads,
    )  # fmt: skip

    t0 = time.perf_counter()
    steer, hists = train_steering(reader, rows, split.val, cfg, seed, warm, path, device, member)
    seconds = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        "member_path": path,
        "device": str(device),
        **threads.record(),
        "seconds": seconds,
        "member_samples_per_second": sum(h.samples for h in hists) / max(seconds, 1e-9),
        "split": _split_record(split),
        "members": [asdict(h) for h in hists],
    }
    init_record = None if init is None else {"weights_sha256": init.card.get("weights_sha256")}
    if member is not None:
        ckpt = new_checkpoint(
            steer, None, kind="member", seed=seed,
            config=config if config is not None else {"train": asdict(cfg)},
            dataset=_dataset_record(data), metrics=metrics, tau=tau, init=init_record,
            member={"index": member, "of": cfg.members},
        )  # fmt: skip
        return TrainResult(ckpt, metrics)
    return _finish(
        data, split, reader, steer, metrics, cfg, seed, tau, init, init_record, config, device
    )


def merge_members(
    data: TrainingSet,
    parts: Sequence[Checkpoint],
    cfg: TrainConfig,
    seed: int = 0,
    tau: float = 0.8,
    init: Checkpoint | None = None,
    config: dict[str, Any] | None = None,
) -> TrainResult:
    """The ensemble from its members' checkpoints (``train_novice(member=k)`` for every k):
    their weights stacked in member order, the ensemble's metrics on ``data`` and, if
    configured, the safety classifier trained on it, as ``train_novice`` would have done."""
    device = resolve_device(cfg.device)
    threads = configure_threads(cfg.threads)
    cards = _check_parts(parts, data, cfg, seed)
    order = sorted(range(len(parts)), key=lambda i: cards[i]["member"]["index"])
    steer = {k: torch.cat([parts[i].steer[k] for i in order]) for k in PARAM_NAMES}
    part_metrics = [cards[i]["metrics"] for i in order]
    seconds = sum(float(m["seconds"]) for m in part_metrics)
    samples = sum(h["samples"] for m in part_metrics for h in m["members"])
    split = _split(data, cfg, seed)
    if (
        split.by != part_metrics[0]["split"]["by"]
        or len(split.train) != part_metrics[0]["split"]["train"]
    ):
        raise DataError(f"{data.root}: the members were trained on another validation split")
    metrics: dict[str, Any] = {
        "member_path": "tasks",
        "device": str(device),
        **threads.record(),
        "member_threads": [m.get("threads") for m in part_metrics],
        "seconds": seconds,
        "member_samples_per_second": samples / max(seconds, 1e-9),
        "split": _split_record(split),
        "members": [h for m in part_metrics for h in m["members"]],
    }
    reader = BatchReader(data.frames, data.labels, device)
    init_record = cards[0].get("init")
    return _finish(
        data, split, reader, steer, metrics, cfg, seed, tau, init, init_record, config, device
    )


def _finish(
    data: TrainingSet,
    split: Split,
    reader: BatchReader,
    steer: dict[str, torch.Tensor],
    metrics: dict[str, Any],
    cfg: TrainConfig,
    seed: int,
    tau: float,
    init: Checkpoint | None,
    init_record: dict[str, Any] | None,
    config: dict[str, Any] | None,
    device: torch.device,
) -> TrainResult:
    """The ensemble's train/val MSE, the optional safety classifier, and the checkpoint."""
    ensemble = StackedNet.from_stacked(steer).to(device)
    # the safety head's labels need the error on every frame; the card's MSE does not
    train_rows = split.train if cfg.safety_head else mse_sample(split.train, TRAIN_MSE_ROWS)
    rows = np.union1d(train_rows, split.val)
    mean = torch.tanh(predict_raw(ensemble, reader, rows)).mean(0).cpu()
    at = torch.from_numpy(rows)
    sq_err = torch.full_like(reader.targets, float("nan"))  # NaN: frames not predicted
    sq_err[at] = (mean - reader.targets[at]) ** 2
    metrics["ensemble_train_mse"] = float(sq_err[train_rows].mean())
    metrics["ensemble_train_mse_rows"] = len(train_rows)
    metrics["ensemble_val_mse"] = float(sq_err[split.val].mean()) if len(split.val) else None
    safety = None
    if cfg.safety_head:
        safety, metrics["safety"] = train_safety(data, split, sq_err, cfg, seed, tau, init, device)
    ckpt = new_checkpoint(
        steer, safety, kind="trained", seed=seed,
        config=config if config is not None else {"train": asdict(cfg)},
        dataset=_dataset_record(data), metrics=metrics, tau=tau, init=init_record,
    )  # fmt: skip
    return TrainResult(ckpt, metrics)


def _split(data: TrainingSet, cfg: TrainConfig, seed: int) -> Split:
    split: Split = split_by_blocks(
        data.track_ids, data.steps, data.row_iterations, cfg.val_fraction, seed,
        cfg.val_block_steps,
    )  # fmt: skip
    if len(split.train) == 0:
        raise DataError(f"{data.root}: no training frames left after the validation split")
    return split


def _split_record(split: Split) -> dict[str, Any]:
    return {
        "by": split.by,
        "train": len(split.train),
        "val": len(split.val),
        "val_groups": list(split.val_groups),
    }


def _dataset_record(data: TrainingSet) -> dict[str, Any]:
    return {
        "path": str(data.root),
        "fingerprint": data.fingerprint,
        "n": len(data),
        "version": data.info.get("version"),
    }


def _check_member(member: int, cfg: TrainConfig) -> None:
    if cfg.members < 2:
        raise DataError(f"--member {member}: one member of an ensemble needs --members >= 2")
    if not 0 <= member < cfg.members:
        raise DataError(
            f"--member {member}: must be in 0..{cfg.members - 1} (--members {cfg.members})"
        )
    if cfg.safety_head:
        raise DataError("--member: the safety head is trained when the members are merged")


def _check_parts(
    parts: Sequence[Checkpoint], data: TrainingSet, cfg: TrainConfig, seed: int
) -> list[dict[str, Any]]:
    """Every member 0..M-1 once, each trained on ``data`` with the same seed and start."""
    cards = [p.card for p in parts]
    for card in cards:
        if card.get("kind") != "member" or not isinstance(card.get("member"), dict):
            raise CheckpointError(f"merge: a {card.get('kind')!r} checkpoint is not one member")
    got = sorted(int(c["member"]["index"]) for c in cards)
    if got != list(range(cfg.members)) or any(c["member"]["of"] != cfg.members for c in cards):
        raise CheckpointError(
            f"merge: expected members 0..{cfg.members - 1} of {cfg.members} once each, got {got}"
        )
    for card in cards:
        k = card["member"]["index"]
        if (card.get("dataset") or {}).get("fingerprint") != data.fingerprint:
            raise CheckpointError(f"merge: member {k} was trained on another training set")
        if card.get("seed") != seed:
            raise CheckpointError(f"merge: member {k} has seed {card.get('seed')}, not {seed}")
        if card.get("init") != cards[0].get("init"):
            raise CheckpointError(f"merge: member {k} was warm-started from another checkpoint")
    return cards
