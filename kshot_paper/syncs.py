"""Host–device synchronisations of a training iteration, counted on the CPU.

On a GPU every read of a tensor's value by Python (``.item()``, ``bool(t)``, ``float(t)``,
``int(t)``, ``.tolist()``, ``.numpy()``) and every ``.cpu()`` waits for the device to finish
what it was given. On the CPU these calls cost nothing, so they go unnoticed; this module
counts them while the code runs, by wrapping those methods of ``torch.Tensor``, and attributes
each to the package's line that made it (the innermost frame in ``kshot_paper``, outside this
module). Reads of tensors that live on the host whatever the trainer's device (the sampler's
buffers, the actions of the host copy of the policy, a replay batch before its transfer) go
through :func:`host_read`, which refuses a tensor on another device and is not counted: they
wait for nothing. Command line::

    python -m kshot_paper.syncs --benchmark cheetah_dir --preset long   # one iteration
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections import Counter
from pathlib import Path

import torch

#: the tensor methods that hand a value to Python (each waits for the device there)
SYNC_METHODS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__")
_PACKAGE = Path(__file__).resolve().parent
_HERE = Path(__file__).resolve()
_HOST_READS = [0]  # > 0 while a declared host read runs: not counted


def host_read(t: torch.Tensor, how: str = "numpy"):
    """``t.numpy()`` (or ``t.tolist()``, ``t.item()``: ``how``) of a tensor the caller keeps on
    the host by construction, on every device: no wait for a device, so :func:`counting_syncs`
    does not count it. A tensor on another device is refused (a read there would wait), so a
    declaration that stops holding on a GPU fails there instead of hiding a sync."""
    if t.device.type != "cpu":
        raise ValueError(f"host_read of a tensor on {t.device}: it is not on the host")
    _HOST_READS[0] += 1
    try:
        return getattr(t, how)()
    finally:
        _HOST_READS[0] -= 1


def _site() -> str:
    """``file:line (function)`` of the innermost package frame that is not this module."""
    frame = sys._getframe(2)
    while frame is not None:
        path = Path(frame.f_code.co_filename)
        if path != _HERE and _PACKAGE in path.parents:
            return f"{path.relative_to(_PACKAGE.parent)}:{frame.f_lineno} ({frame.f_code.co_name})"
        frame = frame.f_back
    return "outside kshot_paper"


def to_device(tensors: dict, device: torch.device) -> dict:
    """``tensors`` (a dict; values other than tensors pass as they are) on ``device``.

    On the CPU the dict itself. Elsewhere the host tensors go in one transfer that does not
    wait: their bytes packed into one pinned buffer, copied with ``non_blocking``, and cut back
    into tensors of the same dtypes, shapes and values on the device.
    """
    if device.type == "cpu":
        return tensors
    return _packed_transfer(tensors, device, pin=True)


def _packed_transfer(tensors: dict, device: torch.device, pin: bool) -> dict:
    """:func:`to_device`'s transfer (``pin``: through pinned memory, the copy not waiting).
    Packed widest dtype first, so that every tensor's bytes start aligned to its dtype."""
    keys = sorted((k for k, v in tensors.items() if isinstance(v, torch.Tensor)),
                  key=lambda k: -tensors[k].element_size())
    parts = [tensors[k].detach().contiguous().reshape(-1).view(torch.uint8) for k in keys]
    packed = torch.empty(sum(p.numel() for p in parts), dtype=torch.uint8, pin_memory=pin)
    torch.cat(parts, out=packed)
    moved = packed.to(device, non_blocking=pin).split([p.numel() for p in parts])
    out = dict(tensors)
    for k, chunk in zip(keys, moved, strict=True):
        out[k] = chunk.view(tensors[k].dtype).view(tensors[k].shape)
    return out


def to_host(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """Copies of float32 device ``tensors`` on the host, in one transfer (one wait)."""
    flat = torch.cat([t.detach().reshape(-1) for t in tensors]).cpu()
    return [v.view(t.shape) for v, t in zip(flat.split([t.numel() for t in tensors]), tensors,
                                            strict=True)]


@contextlib.contextmanager
def counting_syncs():
    """Within the block, count every :data:`SYNC_METHODS` call on a tensor by call site; yields
    the :class:`collections.Counter`. A call made inside another counted one (``tolist`` on a
    tensor that itself reads items) counts once, and a :func:`host_read` not at all."""
    counts: Counter = Counter()
    originals = {name: getattr(torch.Tensor, name) for name in SYNC_METHODS}
    depth = [0]

    def wrap(name, original):
        def counted(self, *args, **kwargs):
            if depth[0] == 0 and _HOST_READS[0] == 0:
                counts[(name, _site())] += 1
            depth[0] += 1
            try:
                return original(self, *args, **kwargs)
            finally:
                depth[0] -= 1
        return counted

    try:
        for name, original in originals.items():
            setattr(torch.Tensor, name, wrap(name, original))
        yield counts
    finally:
        for name, original in originals.items():
            setattr(torch.Tensor, name, original)


def iteration_syncs(benchmark: str, preset: str, warmup: int = 1, host_copies: bool = True,
                    **updates) -> Counter:
    """The syncs of one training iteration at ``benchmark`` × ``preset``, after ``warmup``
    iterations (the first fills the replay buffer, whose updates then run). ``host_copies``:
    the sampler acts with copies of π and φ refreshed from the trainer's, as on a GPU, so that
    the transfers of the weights count too (on the CPU the trainer acts with the modules)."""
    from kshot_paper.config import resolved_config
    from kshot_paper.trainer import KShotTrainer

    cfg = resolved_config([benchmark, preset], {"progress": False, **updates})
    trainer = KShotTrainer(cfg)
    if host_copies:
        trainer.use_host_copies()
    for _ in range(warmup):
        trainer.iterate()
    with counting_syncs() as counts:
        trainer.iterate()
    return counts


def report(counts: Counter, top: int = 15) -> str:
    total = sum(counts.values())
    by_method = Counter()
    for (name, _), n in counts.items():
        by_method[name] += n
    lines = [f"{total} host syncs: " + ", ".join(f"{m} {n}" for m, n in by_method.most_common()),
             "", "| syncs | call | where |", "| --- | --- | --- |"]
    lines += [f"| {n} | {name} | {site} |" for (name, site), n in counts.most_common(top)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from kshot_paper.rules import PRESET_NAMES

    ap = argparse.ArgumentParser(prog="python -m kshot_paper.syncs",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--benchmark", default="cheetah_dir",
                    choices=["nav2d", "cheetah_dir", "cheetah_vel", "ant_dir"])
    ap.add_argument("--preset", default="quick", choices=list(PRESET_NAMES))
    ap.add_argument("--top", type=int, default=15, help="call sites to list (default 15)")
    args = ap.parse_args(argv)
    from kshot_paper.config import check_preset

    try:
        check_preset(args.benchmark, args.preset)
    except ValueError as err:
        ap.error(str(err))
    counts = iteration_syncs(args.benchmark, args.preset)
    print(f"{args.benchmark} {args.preset}, one iteration: {report(counts, args.top)}")
    return 0


if __name__ == "__main__":  # the package's module, whose host_read the package calls
    from kshot_paper.syncs import main as package_main

    sys.exit(package_main())
