"""A fault-injection campaign by hand, at random moments, on real processes: what the tests
check at chosen moments, tried at many.

``python -m tests.fault_campaign [--tries N] [--seed S]`` (from the repository root) runs three
parts and prints, for each, the tries, the runs or records that survived and the ones lost:

- **signals**: a nav2d smoke run on the command line gets SIGTERM or SIGKILL after a random
  delay; it is resumed from its checkpoint (or started afresh when it had none) until it is
  COMPLETED, and its metrics are compared with an uninterrupted run's. Lost: a run whose record
  could not be brought to COMPLETED, or whose metrics differ.
- **publish kills**: a process publishing copies of a record one after another gets SIGKILL
  after a random delay, so the kill lands anywhere inside a copy. Lost: a destination that
  holds something other than a whole record, or a next publish that does not complete.
- **corrupt bytes**: random bytes of a random file of a sealed record, or of a checkpoint, are
  overwritten. Lost: a corrupted file that still loads.

Takes a few minutes at the default tries on two cores; nothing here runs in the test suite.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN_ARGS = ["with", "nav2d", "smoke", "seed=11", "n_iterations=10", "checkpoint_every=1",
            "eval_every=2", "progress=False"]


def train(runs: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "kshot_paper.train", *RUN_ARGS, *extra,
                             "-F", str(runs), "--loglevel", "ERROR"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def metrics(run_dir: Path) -> dict:
    """Steps and values of every metric (sacred's timestamps differ between any two runs)."""
    m = json.loads((run_dir / "metrics.json").read_text())
    return {k: (v["steps"], v["values"]) for k, v in m.items()}


def newest(runs: Path) -> Path | None:
    dirs = [p for p in runs.iterdir() if p.name.isdigit()] if runs.exists() else []
    return max(dirs, key=lambda p: int(p.name)) if dirs else None


def signals(tries: int, rng: random.Random, work: Path) -> tuple[int, int, dict]:
    from kshot_paper.records import load_record

    ref_runs = work / "reference"
    proc = train(ref_runs)
    proc.wait()
    reference = metrics(newest(ref_runs))
    survived, outcomes = 0, {}
    for i in range(tries):
        runs = work / f"signal{i}"
        sig = rng.choice([signal.SIGTERM, signal.SIGKILL])
        proc = train(runs)
        time.sleep(rng.uniform(1.0, 9.0))
        proc.send_signal(sig)
        proc.wait()
        first = newest(runs)
        status = load_record(first, strict=False).status if first else "no record"
        key = f"{sig.name} -> {status}"
        outcomes[key] = outcomes.get(key, 0) + 1
        for _ in range(3):  # resume until COMPLETED (a resume is a run like any other)
            last = newest(runs)
            if last and load_record(last, strict=False).status == "COMPLETED":
                break
            has_checkpoint = last is not None and (last / "checkpoint.pt").exists()
            train(runs, *([f"resume={last}"] if has_checkpoint else [])).wait()
        last = newest(runs)
        if (last and load_record(last).status == "COMPLETED"
                and metrics(last) == reference):
            survived += 1
        else:
            print(f"  lost: try {i} ({key}), {last}", file=sys.stderr)
    return survived, tries - survived, outcomes


PUBLISH_LOOP = """
import itertools, sys
from pathlib import Path
from kshot_paper import records
src, dest = sys.argv[1], Path(sys.argv[2])
print("ready", flush=True)
for k in itertools.count():
    records.publish(src, dest / str(k))
"""


def publish_kills(tries: int, rng: random.Random, work: Path, src: Path) -> tuple[int, int]:
    """Each try publishes copies of ``src`` one after another into a fresh folder until the
    kill; every copy there must then be a whole record or absent, and publishing the copy the
    kill cut must complete."""
    from kshot_paper import records

    survived = 0
    for i in range(tries):
        dest = work / "pub" / f"p{i}"
        proc = subprocess.Popen([sys.executable, "-c", PUBLISH_LOOP, str(src), str(dest)],
                                cwd=ROOT, stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()
        time.sleep(rng.uniform(0.0, 0.3))
        proc.kill()
        proc.wait()
        copies = sorted((p for p in dest.glob("*") if not p.name.startswith(".")),
                        key=lambda p: int(p.name)) if dest.exists() else []
        ok = True
        for copy in copies:
            try:
                ok = ok and records.load_record(copy).status == "COMPLETED"
            except (ValueError, OSError):
                ok = False  # a half-written record at a destination
        cut = dest / str(len(copies))  # the copy the kill interrupted
        ok = ok and records.load_record(records.publish(src, cut)).status == "COMPLETED"
        survived += ok
        if not ok:
            print(f"  lost: publish try {i}, {dest}", file=sys.stderr)
    return survived, tries - survived


def corrupt_bytes(tries: int, rng: random.Random, work: Path, src: Path,
                  ckpt: Path) -> tuple[int, int]:
    from kshot_paper import records
    from kshot_paper.checkpoint import CheckpointError, load_checkpoint

    refused = 0
    for i in range(tries):
        if i % 2:
            target = work / f"ckpt{i}" / "checkpoint.pt"
            target.parent.mkdir()
            shutil.copy(ckpt, target)
        else:
            dest = records.publish(src, work / "sealed" / f"r{i}")
            target = rng.choice(sorted(p for p in dest.iterdir() if p.stat().st_size))
        data = bytearray(target.read_bytes())
        at = rng.randrange(len(data))
        n = min(rng.randint(1, 50), len(data) - at)
        data[at:at + n] = bytes(b ^ rng.randint(1, 255) for b in data[at:at + n])
        target.write_bytes(bytes(data))
        try:
            if i % 2:
                load_checkpoint(target)
            else:
                records.load_record(target.parent)
            print(f"  lost: {target} loads after bytes {at}..{at + n} changed", file=sys.stderr)
        except (CheckpointError, records.CorruptRecordError):
            refused += 1
    return refused, tries - refused


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.fault_campaign",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--tries", type=int, default=12, help="tries per part (default 12)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.tries < 1:
        parser.error(f"--tries {args.tries}: give at least 1")
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="kshot-faults-") as tmp:
        work = Path(tmp)
        t0 = time.time()
        ok, lost, outcomes = signals(args.tries, rng, work)
        print(f"signals: {args.tries} tries, {ok} survived, {lost} lost; first runs ended "
              + ", ".join(f"{k} ×{v}" for k, v in sorted(outcomes.items()))
              + f" ({time.time() - t0:.0f} s)")
        src = newest(work / "reference")
        ok, lost = publish_kills(args.tries, rng, work, src)
        print(f"publish kills: {args.tries} tries, {ok} survived, {lost} lost")
        ok, lost = corrupt_bytes(2 * args.tries, rng, work, src, src / "checkpoint.pt")
        print(f"corrupt bytes: {2 * args.tries} tries (records and checkpoints alternating), "
              f"{ok} refused by name, {lost} loaded")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
