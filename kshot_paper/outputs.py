"""Where the notebooks and ``kshot_paper.reproduce`` write, anchored to the repository.

Every default output path is resolved from the package's own location, never from the working
directory, so a notebook writes to the same place whether it runs under ``make reproduce``,
papermill's command line from any folder, or JupyterLab (whose kernel starts in
``notebooks/``). A relative path given as a parameter is taken relative to the repository root.

Per preset: training records go to ``runs/<preset>/records/`` and figures to
``runs/<preset>/figures/``; the committed ``figures/`` are written only when a command names them
(``make figures``, or ``figures_dir="figures"``). The ``smoke`` preset (seconds of training, for
tests) is refused any path inside the committed ``figures/`` or ``records/``.
"""

from __future__ import annotations

from pathlib import Path

#: The repository root (the folder that holds ``kshot_paper/``).
ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "figures"  # the committed figures
RECORDS = ROOT / "records"  # the committed sacred records
RUNS = ROOT / "runs"  # everything a run writes that is not committed
SMOKE = "smoke"


def resolve(path: str | Path) -> Path:
    """An absolute path; a relative one is taken relative to the repository root."""
    path = Path(path).expanduser()
    return (path if path.is_absolute() else ROOT / path).resolve()


def run_dir(preset: str) -> Path:
    """``runs/<preset>``: the preset's records, executed notebooks and summaries."""
    return RUNS / preset


def records_dir(preset: str, benchmark: str | None = None) -> Path:
    """Where training at ``preset`` writes its sacred records (one folder per benchmark)."""
    out = run_dir(preset) / "records"
    return out / benchmark if benchmark else out


def figures_dir(preset: str) -> Path:
    """``runs/<preset>/figures``: a batch never overwrites the committed ``figures/`` unless
    it is given that folder."""
    return run_dir(preset) / "figures"


def published_records(preset: str) -> Path:
    """The records the figures notebook draws from by default: the committed
    ``records/<preset>`` (``runs/smoke/records`` for ``smoke``, which commits none)."""
    return records_dir(SMOKE) if preset == SMOKE else RECORDS / preset


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def writable(preset: str, path: str | Path) -> Path:
    """``path`` resolved (:func:`resolve`), refused for ``smoke`` inside the committed
    ``figures/`` or ``records/``: raises ValueError naming it before anything is written."""
    p = resolve(path)
    if preset == SMOKE:
        for folder in (FIGURES, RECORDS):
            if _inside(p, folder):
                raise ValueError(
                    f"preset='smoke' must not write into {folder.relative_to(ROOT)}/ "
                    f"(got {p}); smoke outputs go under {run_dir(SMOKE).relative_to(ROOT)}/")
    return p


def outputs(preset: str, benchmark: str | None = None, *, figures: str | Path | None = None,
            records: str | Path | None = None) -> tuple[Path, Path]:
    """The figures and records folders a notebook at ``preset`` writes to.

    ``None`` takes the preset's default (:func:`figures_dir`, :func:`records_dir`); a given path
    is resolved from the repository root. Both pass :func:`writable`.
    """
    fig = figures_dir(preset) if figures is None else figures
    rec = records_dir(preset, benchmark) if records is None else records
    return writable(preset, fig), writable(preset, rec)
