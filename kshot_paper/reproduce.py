"""Run every notebook through papermill at one preset: ``python -m kshot_paper.reproduce``.

``make reproduce PRESET=smoke|quick|paper`` calls this. Executed notebooks are written beside
the run records (``runs/<preset>/executed/``), never over the sources; the sacred records go to
``runs/<preset>/records/<benchmark>/`` and the figures to ``runs/<preset>/figures/``;
``--figures figures`` replaces the committed ones (``make figures`` does, from the committed
records). The ``smoke`` preset (seconds, used by the tests) is refused any output inside
``figures/`` or ``records/`` (``kshot_paper.outputs``). The defaults
are anchored to the repository, whatever the working directory. A failing notebook
stops the batch with the failing cell's error and the path of its executed copy.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from kshot_paper import outputs

ROOT = outputs.ROOT
NOTEBOOKS = ROOT / "notebooks"
PRESETS = ("smoke", "quick", "long", "strong", "paper")
MUJOCO_ONLY = ("long", "strong")  # presets that only the MuJoCo benchmarks have
MUJOCO = ("cheetah_dir", "cheetah_vel", "ant_dir")
KERNEL = "kshot-paper"


@dataclass(frozen=True)
class Job:
    name: str  # the executed copy's name
    notebook: str  # the source notebook in notebooks/
    parameters: dict


def plan(preset: str, out: Path, figures: Path, only: list[str] | None = None,
         records: Path | None = None) -> list[Job]:
    """The notebooks of one preset, in order (the figures notebook last)."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not allowed; choose one of {list(PRESETS)}")
    records = out / "records" if records is None else records
    common = {"preset": preset, "figures_dir": str(figures)}
    jobs = [] if preset in MUJOCO_ONLY else [
        Job("bias_analysis", "bias_analysis.ipynb",
            {**common, "summary_path": str(out / "bias_summary.json")}),
        Job("nav2d", "nav2d.ipynb", {**common, "records_dir": str(records / "nav2d")})]
    jobs += [Job(f"mujoco_{b}", "mujoco.ipynb",
                 {**common, "benchmark": b, "records_dir": str(records / b)}) for b in MUJOCO]
    jobs.append(Job("figures", "figures.ipynb",
                    {"preset": preset, "records_dir": str(records), "figures_dir": str(figures)}))
    if only:
        names = {j.name for j in jobs}
        bad = [o for o in only if o not in names]
        if bad:
            raise ValueError(f"--only {bad} is not allowed; choose from {sorted(names)}")
        jobs = [j for j in jobs if j.name in only]
    return jobs


def ipc_kernel_manager():
    """A kernel manager whose kernels talk over Unix sockets beside their connection file: no
    TCP port opens, and ipykernel has no unencrypted-TCP warning to print at every start."""
    from jupyter_client.manager import AsyncKernelManager
    from traitlets import CaselessStrEnum

    class IpcKernelManager(AsyncKernelManager):
        transport = CaselessStrEnum(["tcp", "ipc"], default_value="ipc", config=True)

    return IpcKernelManager


def run_jobs(jobs: list[Job], out: Path) -> list[Path]:
    import papermill as pm

    executed_dir = out / "executed"
    executed_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for i, job in enumerate(jobs, start=1):
        dst = executed_dir / f"{job.name}.ipynb"
        print(f"[{i}/{len(jobs)}] {job.notebook} -> {dst}  {job.parameters}", flush=True)
        t0 = time.perf_counter()
        try:
            pm.execute_notebook(str(NOTEBOOKS / job.notebook), str(dst),
                                parameters=job.parameters, kernel_name=KERNEL,
                                cwd=str(NOTEBOOKS), progress_bar=True,
                                # the notebook's own lines (runs skipped, trained, left)
                                stdout_file=sys.stdout,
                                kernel_manager_class=ipc_kernel_manager())
        except pm.PapermillExecutionError as err:
            print(f"\nFAILED: {job.notebook} (cell {err.exec_count}): {err.ename}: {err.evalue}"
                  f"\nexecuted copy with the traceback: {dst}", file=sys.stderr)
            raise SystemExit(1) from None
        print(f"    done in {time.perf_counter() - t0:.0f} s", flush=True)
        written.append(dst)
    return written


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick",
                    help="smoke | quick | long, strong (MuJoCo only) | paper (default quick)")
    ap.add_argument("--out", default=None, help="records and executed notebooks "
                    "(default runs/<preset>)")
    ap.add_argument("--figures", default=None, help="figure folder (default "
                    "<out>/figures; give figures to replace the committed ones)")
    ap.add_argument("--only", nargs="*", default=None, help="run only these notebooks")
    ap.add_argument("--records", default=None, help="sacred records (default <out>/records); "
                    "e.g. --only figures --records records/quick redraws the committed figures")
    args = ap.parse_args(argv)
    if args.preset not in PRESETS:
        ap.error(f"--preset {args.preset!r} is not allowed; choose one of {list(PRESETS)}")
    # a path typed on the command line is the shell's (relative to the working directory);
    # the defaults are anchored to the repository
    out = Path(args.out).resolve() if args.out else outputs.run_dir(args.preset)
    figures = Path(args.figures).resolve() if args.figures else out / "figures"
    records = Path(args.records).resolve() if args.records else out / "records"
    jobs = plan(args.preset, out, figures, args.only, records)
    trains = any(j.name != "figures" for j in jobs)  # only the training notebooks write records
    try:
        for path in (out, figures, *([records] if trains else [])):
            outputs.writable(args.preset, path)
    except ValueError as err:
        ap.error(str(err))
    t0 = time.perf_counter()
    run_jobs(jobs, out)
    print(f"\nall {len(jobs)} notebooks done in {time.perf_counter() - t0:.0f} s"
          f"\n  figures:   {figures}\n  records:   {records}"
          f"\n  notebooks: {out / 'executed'}")


if __name__ == "__main__":
    main()
