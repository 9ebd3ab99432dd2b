"""Benchmark BICNet training throughput: one optimiser step, and reading a training frame.

    python bench/bench_train.py [--size 256] [--batch 8] [--steps 12] [--data DIR]
        [--head official|hires] [--dropout 0.5] [--compile] [--slope-weight W]

Prints the median wall time of one AdamW step (forward, cascade loss, backward, update;
dropout 0.5, train mode) and the images per second, for the loss at the heads' resolution
("nearest", the shipped checkpoint's recipe), at the labels' ("full") and as block soft
targets at the heads' ("soft": every label pixel, no full-size logits), in contiguous and
channels_last memory formats (with ``--compile``, the model also under ``torch.compile``,
its first step's compile time printed apart). With ``--slope-weight W`` each setting is also
timed with a tenth of the label pixels coded unsafe by slope alone and counted W times
(``bennu-hd train --slope-weight``). Then, with ``--data`` (a ``bennu-hd generate``
dataset), the median time to read one frame for training: the whole frame (``Dataset[k]``:
image, both labels, depth/shadow npz, metadata) against ``Dataset.image_and_label``, and the
image with both labels coded as a slope-weighted run reads them (``Dataset.label`` for the second).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from pathlib import Path

import torch

from perception.bicnet import BICNet, cascade_loss
from perception.metrics import SLOPE_ALONE_LABEL, slope_alone_coded


def step_seconds(size: int, batch: int, steps: int, resolution: str, channels_last: bool,
                 head: str = "official", dropout: float = 0.5,
                 compile: bool = False,
                 slope_weight: float = 1.0) -> tuple[float, float]:  # fmt: skip
    """(median seconds of one training step after two warm-up steps, seconds of the first).

    With ``compile`` the forward runs under ``torch.compile`` (the backward through its
    graph), so the first step holds the compilation. With ``slope_weight`` other than 1, a
    tenth of the label pixels are unsafe by slope alone and weighted so.
    """
    torch.manual_seed(0)
    model = BICNet(num_classes=2, in_channels=1, dropout=dropout, head=head)
    img = torch.rand(batch, 1, size, size)
    lab = (torch.rand(batch, size, size) < 0.5).long()
    if slope_weight != 1.0:
        lab[torch.rand(batch, size, size) < 0.1] = SLOPE_ALONE_LABEL
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
        img = img.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    forward = torch.compile(model) if compile else model
    times = []
    for _ in range(steps + 2):
        t0 = time.perf_counter()
        loss = cascade_loss(forward(img), lab, resolution=resolution, slope_weight=slope_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[2:]), times[0]


def read_ms(data: Path, frames: int = 24) -> tuple[float, float, float]:
    """Median ms per frame: the full read, the training read, and the slope-weighted
    training read (the image, both labels, coded)."""
    from hd_gym.dataset import Dataset

    ds = Dataset(data)
    n = min(frames, len(ds))
    full, light, coded = [], [], []
    for k in range(n):
        t0 = time.perf_counter()
        ds[k]
        t1 = time.perf_counter()
        ds.image_and_label(k)
        t2 = time.perf_counter()
        _, label = ds.image_and_label(k, "slope_roughness")
        rough = ds.label(k, "roughness_only")
        slope_alone_coded(label, rough)
        t3 = time.perf_counter()
        full.append(t1 - t0)
        light.append(t2 - t1)
        coded.append(t3 - t2)
    return tuple(1e3 * statistics.median(x) for x in (full, light, coded))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--losses", default="nearest,full,soft", help="comma-separated")
    ap.add_argument("--head", choices=("official", "hires"), default="official")
    ap.add_argument("--dropout", type=float, default=0.5)
    ap.add_argument("--slope-weight", type=float, default=None, metavar="W",
                    help="also time each setting with slope-alone pixels weighted W "
                    "times")  # fmt: skip
    ap.add_argument("--compile", action="store_true",
                    help="also time each setting with the model under torch.compile")  # fmt: skip
    args = ap.parse_args()
    print(f"BICNet ({args.head} head, dropout {args.dropout}) training step, batch {args.batch} "
          f"at {args.size} px, {torch.get_num_threads()} torch threads, "
          f"median of {args.steps}")  # fmt: skip
    base = None
    for res in args.losses.split(","):
        for cl in (False, True):
            weights = (
                (1.0,) if args.slope_weight is None or res == "soft" else (1.0, args.slope_weight)
            )
            compiles = (False, True) if args.compile else (False,)
            for comp, sw in itertools.product(compiles, weights):
                s, first = step_seconds(args.size, args.batch, args.steps, res, cl, args.head,
                                        args.dropout, comp, sw)  # fmt: skip
                base = base or s
                fmt = ("channels_last" if cl else "contiguous") + (", compiled" if comp else "")
                fmt += f", slope x{sw:g}" if sw != 1.0 else ""
                extra = f"; first step {first:.0f} s (compiling)" if comp else ""
                print(f"  loss {res:>7}, {fmt:>23}: {s:.3f} s, "
                      f"{args.batch / s:5.1f} images/s ({base / s:.2f}x){extra}")  # fmt: skip
    if args.data is not None:
        full, light, coded = read_ms(args.data)
        print(f"reading a training frame: {full:.2f} ms whole frame, {light:.2f} ms image and "
              f"label ({full / light:.1f}x), {coded:.2f} ms image and both labels coded (slope "
              "weight)")  # fmt: skip


if __name__ == "__main__":
    main()
