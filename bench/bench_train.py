"""Benchmarks of rgdagger.train: per-frame novice latency and training throughput.

Rows (medians of several repeats, ratios measured in the same run):
- predict latency for 1 and 10 members: the stacked grouped forward (what EnsembleNovice
  uses) against vmap over functional_call and a Python loop over member networks;
- one network's training samples/s: channels_last against the default layout (synthetic
  in-memory loop of a plain PilotNet), and the real loop (memory-mapped set, sorted batches,
  the trainer's one loop ``fit`` with M = 1) against that synthetic bound;
- a ten-member ensemble's member-samples/s by each path (sequential, batched) against the
  single network's samples/s.

Run: ``.venv/bin/python -m bench.bench_train [--quick]``.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from rgdagger.config.train import TrainConfig
from rgdagger.train.data import TrainingSet
from rgdagger.train.ensemble import EnsembleNovice, StackedNet, stack_states
from rgdagger.train.model import PilotNet
from rgdagger.train.synthetic import make_synthetic_set
from rgdagger.train.trainer import (
    BatchReader,
    configure_threads,
    fit,
    init_net,
    resolve_device,
    seed_torch,
)


def median_time(fn: Callable[[], object], repeats: int, inner: int = 1) -> float:
    """Median seconds per call of ``fn`` over ``repeats`` timings of ``inner`` calls."""
    for _ in range(max(3, inner)):  # warm-up: oneDNN builds its kernels on the first calls
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t) / inner)
    return statistics.median(times)


def row(
    bench: str, metric: str, value: float, unit: str, ratio: float | None = None, bound: str = ""
) -> dict:
    return {
        "bench": bench,
        "metric": metric,
        "value": round(value, 3),
        "unit": unit,
        "ratio": None if ratio is None else round(ratio, 3),
        "bound": bound,
    }


# --- inference -------------------------------------------------------------------------------


def bench_predict(members: int, repeats: int, inner: int) -> list[dict]:
    torch.manual_seed(0)
    nets = [PilotNet().eval() for _ in range(members)]
    frame = np.random.default_rng(0).integers(0, 256, (66, 200, 3), dtype=np.uint8)
    x = torch.from_numpy(frame)[None]
    novice = EnsembleNovice(stack_states([n.state_dict() for n in nets]))
    plain = StackedNet.from_members(nets).eval()  # default layout
    params, buffers = torch.func.stack_module_state(nets)
    base = copy.deepcopy(nets[0]).to("meta")

    def one(p, b, xx):
        return torch.func.functional_call(base, (p, b), (xx,))

    vmapped = torch.vmap(one, in_dims=(0, 0, None))
    with torch.inference_mode():
        t_novice = median_time(lambda: novice.predict(frame), repeats, inner)
        t_plain = median_time(lambda: plain(x), repeats, inner)
        t_vmap = median_time(lambda: vmapped(params, buffers, x), repeats, inner)
        t_loop = median_time(lambda: [n(x) for n in nets], repeats, inner)
    b = f"predict, {members} member{'s' if members > 1 else ''}"
    loop = "a Python loop over the member networks"
    return [
        row(
            b,
            "EnsembleNovice.predict (stacked, channels_last)",
            t_novice * 1e6,
            "µs/frame",
            t_loop / t_novice,
            loop,
        ),
        row(
            b, "stacked forward, default layout", t_plain * 1e6, "µs/frame", t_loop / t_plain, loop
        ),
        row(b, "vmap(functional_call)", t_vmap * 1e6, "µs/frame", t_loop / t_vmap, loop),
        row(b, "member loop", t_loop * 1e6, "µs/frame", 1.0, loop),
    ]


# --- training --------------------------------------------------------------------------------


def synthetic_rate(
    channels_last: bool, batches: list[tuple[torch.Tensor, torch.Tensor]], device: torch.device
) -> float:
    """Samples/s of the bare step on batches already in memory (no reading, no indexing,
    no bookkeeping): the compute bound of the real loop, same model and batch size."""
    seed_torch(0, 0, 0)
    net = PilotNet()
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    net = net.to(device).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batches = [(x.to(device), y.to(device)) for x, y in batches]

    def run() -> None:
        for xb, yb in batches:
            loss = torch.nn.functional.mse_loss(torch.tanh(net(xb)), yb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()

    run()  # warm-up
    t = time.perf_counter()
    run()
    return sum(len(x) for x, _ in batches) / (time.perf_counter() - t)


def real_rate(data: TrainingSet, cfg: TrainConfig, rows: np.ndarray, device: torch.device) -> float:
    """Samples/s of the trainer's loop on one network, the memory-mapped set (no validation)."""
    reader = BatchReader(data.frames, data.labels, device)
    net, rngs = init_net(0, 0, [0], cfg, device)
    (hist,) = fit(net, reader, [rows], rows[:0], cfg, rngs, cfg.epochs)
    return hist.samples / hist.seconds


def ensemble_rates(
    data: TrainingSet, cfg: TrainConfig, members: int, device: torch.device, rows: np.ndarray
) -> tuple[float, float]:
    """Member-samples/s of the sequential and the batched path (each member on ``rows``)."""
    reader = BatchReader(data.frames, data.labels, device)
    boot = [np.random.default_rng(m).choice(rows, size=len(rows)) for m in range(members)]
    t0 = time.perf_counter()
    samples = 0
    for m in range(members):
        net, rngs = init_net(0, 0, [m], cfg, device)
        (hist,) = fit(net, reader, boot[m : m + 1], rows[:0], cfg, rngs, cfg.epochs)
        samples += hist.samples
    seq = samples / (time.perf_counter() - t0)
    stacked, rngs = init_net(0, 0, range(members), cfg, device)
    hists = fit(stacked, reader, boot, rows[:0], cfg, rngs, cfg.epochs)
    batched = sum(h.samples for h in hists) / hists[0].seconds
    return seq, batched


def main(quick: bool = False) -> list[dict]:
    threads = configure_threads(0).count  # python -m bench pins it (OMP_NUM_THREADS)
    device = resolve_device("auto")
    repeats = 3 if quick else 5
    rows: list[dict] = []
    for members in (1, 10):
        rows += bench_predict(members, repeats, inner=20 if quick else 100)

    n, members = (128, 3) if quick else (512, 10)
    bs = 64
    with tempfile.TemporaryDirectory() as tmp:
        data = TrainingSet.open(make_synthetic_set(Path(tmp) / "set", n=n, tracks=8, members=1))
        all_rows = np.arange(n)
        cfg = TrainConfig(epochs=1, batch_size=bs, progress=False, threads=threads)
        order = np.random.default_rng(0).permutation(n)
        batches = []
        for i in range(0, n - bs + 1, bs):
            idx = np.sort(order[i : i + bs])
            batches.append(
                (
                    torch.from_numpy(np.array(data.frames[idx])),
                    torch.from_numpy(data.labels[idx].copy()),
                )
            )
        # interleaved repeats; ratios are medians of same-repeat ratios (shared, noisy machine)
        m = {k: [] for k in ("cl", "default", "real", "seq", "bat")}
        for _ in range(repeats):
            m["cl"].append(synthetic_rate(True, batches, device))
            m["default"].append(synthetic_rate(False, batches, device))
            m["real"].append(real_rate(data, cfg, all_rows, device))
            seq, bat = ensemble_rates(data, cfg, members, device, all_rows)
            m["seq"].append(seq)
            m["bat"].append(bat)

    def med(key: str) -> float:
        return statistics.median(m[key])

    def ratio(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(m[a], m[b], strict=True))

    tb = f"train, batch {bs}, {device}, {threads} threads"
    rows += [
        row(
            tb,
            "synthetic loop, channels_last",
            med("cl"),
            "samples/s",
            ratio("cl", "default"),
            "synthetic loop, default layout",
        ),
        row(tb, "synthetic loop, default layout", med("default"), "samples/s", 1.0, "itself"),
        row(
            tb,
            "real loop (memmap, fit)",
            med("real"),
            "samples/s",
            ratio("real", "cl"),
            "synthetic in-memory loop, channels_last (the compute bound; target >= 0.9)",
        ),
        row(
            tb,
            f"{members} members, sequential path",
            med("seq"),
            "member-samples/s",
            ratio("seq", "real"),
            "one network's real loop (target on CPU >= 0.9)",
        ),
        row(
            tb,
            f"{members} members, batched path",
            med("bat"),
            "member-samples/s",
            ratio("bat", "seq"),
            "sequential path (target on GPU >= 3)",
        ),
    ]
    print_table(rows)
    return rows


def print_table(rows: list[dict]) -> None:
    print("| bench | metric | value | unit | ratio | against |")
    print("| --- | --- | ---: | --- | ---: | --- |")
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}x"
        cells = (r["bench"], r["metric"], f"{r['value']:.1f}", r["unit"], ratio, r["bound"])
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, few repeats")
    main(quick=parser.parse_args().quick)
