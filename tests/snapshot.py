"""Snapshots of the resolved named configs and of the smoke runs' logged metrics.

``python -m tests.snapshot`` (from the repository root) rewrites ``tests/data/configs.json`` and
``tests/data/smoke_metrics.json`` from the code as it is; ``tests/test_snapshots.py`` compares
the code against them. Regenerate them, and say why in the commit, only when a change is meant to
alter what a named config resolves to or the floats a run logs (e.g. a faster kernel that rounds
differently); a refactoring must leave both files unchanged.

The metrics are bitwise only on CPUs of the vendor that wrote them (``tests/data/machine.json``):
the math libraries pick other kernels on another vendor's CPU, and a smoke run's MuJoCo steps
carry their last-bit differences on to at most 0.7 % (measured: AMD against the Intel-written
snapshot), so there the comparison allows :data:`OTHER_CPU_RTOL`.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

from sacred.observers import RunObserver

DATA = Path(__file__).resolve().parent / "data"
CONFIGS = DATA / "configs.json"
METRICS = DATA / "smoke_metrics.json"
MACHINE = DATA / "machine.json"
#: relative tolerance of the metrics on a CPU of another vendor than the snapshot's
OTHER_CPU_RTOL = 2e-2

BENCHMARKS = ("nav2d", "cheetah_dir", "cheetah_vel", "ant_dir")
PRESETS = ("smoke", "quick", "long", "strong", "paper")
REFERENCES = ((), ("oracle",), ("random",))

#: smoke runs: (named configs after ``<benchmark> smoke``, config updates), per benchmark.
SMOKE_METHODS = {"kshot": ((), {}), "oracle": (("oracle",), {}), "random": (("random",), {})}
NAV2D_METHODS = {"score": ((), {"adaptation": "score"}),
                 "reinforce": ((), {"outer_estimator": "reinforce"}),
                 "first_order": ((), {"first_order": True}),
                 "none": ((), {"adaptation": "none"})}


def named_combinations() -> list[list[str]]:
    """Every ``<benchmark> <preset> [oracle|random]`` list of named configs (the presets the
    benchmark has: another is refused)."""
    from kshot_paper.config import PRESETS as SIZES

    return [[b, p, *r] for b, p, r in itertools.product(BENCHMARKS, PRESETS, REFERENCES)
            if p in SIZES[b]]


def resolved_config(named: list[str]) -> dict:
    """The config sacred resolves for these named configs (JSON-shaped: tuples become lists)."""
    from kshot_paper.train import ex  # the experiment with its main function

    run = ex._create_run(named_configs=named, options={"--loglevel": "ERROR"})
    return json.loads(json.dumps(dict(run.config)))


def all_configs() -> dict[str, dict]:
    return {" ".join(named): resolved_config(named) for named in named_combinations()}


def pack_configs(configs: dict[str, dict]) -> dict:
    """The fixture's form: the values every combination shares once, then each one's others."""
    first = next(iter(configs.values()))
    common = {k: v for k, v in first.items() if all(c.get(k, v) == v and k in c
                                                    for c in configs.values())}
    return {"common": common, "combinations": {
        name: {k: v for k, v in c.items() if k not in common} for name, c in configs.items()}}


def write_configs(packed: dict) -> None:
    """One line for the shared values, one per combination (small diffs when one changes)."""
    lines = [f"  {json.dumps(name)}: {json.dumps(own, sort_keys=True)}"
             for name, own in sorted(packed["combinations"].items())]
    CONFIGS.write_text(f'{{"common": {json.dumps(packed["common"], sort_keys=True)},\n'
                       ' "combinations": {\n' + ",\n".join(lines) + "}}\n")


def unpack_configs(packed: dict) -> dict[str, dict]:
    return {name: {**packed["common"], **own} for name, own in packed["combinations"].items()}


class MetricsCapture(RunObserver):
    """Keeps every logged scalar, in order, as (step, value) per name."""

    def __init__(self):
        self.metrics: dict[str, list] = {}

    def log_metrics(self, metrics_by_name, info):
        for name, m in metrics_by_name.items():
            self.metrics.setdefault(name, []).extend(
                [step, value] for step, value in zip(m["steps"], m["values"], strict=True))


def smoke_runs() -> dict[str, tuple[list[str], dict]]:
    runs = {}
    for bench in BENCHMARKS:
        methods = {**SMOKE_METHODS, **(NAV2D_METHODS if bench == "nav2d" else {})}
        for method, (named, updates) in methods.items():
            runs[f"{bench} {method}"] = ([bench, "smoke", *named], updates)
    return runs


def smoke_metrics(named: list[str], updates: dict) -> dict[str, list]:
    """The metrics ``with <named> <updates>`` logs (values as ``float.hex``: bitwise)."""
    from kshot_paper.train import ex  # the experiment with its main function

    capture = MetricsCapture()
    ex.observers.append(capture)
    try:
        ex.run(named_configs=named, config_updates={"progress": False, **updates},
               options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(capture)
    return {name: [[step, float(v).hex()] for step, v in pairs]
            for name, pairs in capture.metrics.items()}


def cpu_vendor() -> str:
    """This CPU's vendor (``vendor_id`` of /proc/cpuinfo, else the platform's processor)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def metrics_match(got: dict[str, list], want: dict[str, list], bitwise: bool) -> list[str]:
    """What differs between two :func:`smoke_metrics` results: every metric, step and value
    bitwise, or with ``bitwise=False`` the values to :data:`OTHER_CPU_RTOL` (relative to the
    larger, with an absolute floor of 1e-6)."""
    if sorted(got) != sorted(want):
        return [f"metric names differ: {sorted(set(got) ^ set(want))}"]
    out = []
    for name in sorted(want):
        if [s for s, _ in got[name]] != [s for s, _ in want[name]]:
            out.append(f"{name}: steps differ")
            continue
        for (step, a), (_, b) in zip(got[name], want[name], strict=True):
            x, y = float.fromhex(a), float.fromhex(b)
            if (x != y) if bitwise else \
                    abs(x - y) > OTHER_CPU_RTOL * max(abs(x), abs(y)) + 1e-6:
                out.append(f"{name} at step {step}: {x!r} against the snapshot's {y!r}")
    return out


def all_smoke_metrics() -> dict[str, dict]:
    return {key: smoke_metrics(named, updates) for key, (named, updates) in smoke_runs().items()}


def main() -> None:
    DATA.mkdir(exist_ok=True)
    write_configs(pack_configs(all_configs()))
    METRICS.write_text(json.dumps(all_smoke_metrics(), sort_keys=True) + "\n")
    MACHINE.write_text(json.dumps({"cpu_vendor": cpu_vendor()}) + "\n")
    print(f"wrote {CONFIGS.name}, {METRICS.name} and {MACHINE.name}")


if __name__ == "__main__":
    main()
