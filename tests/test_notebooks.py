"""Every notebook runs through papermill at the smoke preset and writes valid figures."""

import contextlib
import io
import json
import sys
from pathlib import Path

import pytest
from PIL import Image

from kshot_paper import reproduce

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
EXPECTED_FIGURES = ["bias_analysis", "fig2_nav2d_learning_curve", "fig3_nav2d_exploration",
                    "fig3_nav2d_exploration_context_only", "fig3_nav2d_exploration_score",
                    "fig4_cheetah_dir", "fig4_cheetah_vel", "fig4_ant_dir", "nav2d_critic_check",
                    "nav2d_critic_check_collapses"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_source_notebook_is_diffable_and_names_an_existing_kernel(path):
    from jupyter_client.kernelspec import KernelSpecManager

    nb = json.loads(path.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in code)
    assert [c for c in code if "parameters" in c.get("metadata", {}).get("tags", [])]
    kernel = nb["metadata"]["kernelspec"]["name"]
    assert kernel == reproduce.KERNEL
    assert kernel in KernelSpecManager().find_kernel_specs()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_cell_has_a_valid_unique_id(path):
    """nbformat 4.5 cell ids (without them nbformat warns MissingIDFieldWarning and adds some)."""
    import nbformat

    nb = json.loads(path.read_text())
    assert (nb["nbformat"], nb["nbformat_minor"]) >= (4, 5)
    ids = [c.get("id") for c in nb["cells"]]
    assert None not in ids and len(set(ids)) == len(ids)
    nbformat.validate(nbformat.reads(path.read_text(), as_version=4))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_opens_clean_in_jupyterlab(path):
    """Opening a notebook and starting its kernel changes nothing a save would write: the file
    is in the form Jupyter saves (nbformat's JSON and a final newline), and its language_info
    is the one the kernel reports (JupyterLab writes that on connect), Python's patch version
    aside."""
    import nbformat
    from ipykernel.ipkernel import IPythonKernel

    text = path.read_text()
    assert text == nbformat.writes(nbformat.reads(text, as_version=4)) + "\n"
    ours = dict(json.loads(text)["metadata"]["language_info"])
    kernel = dict(IPythonKernel.language_info)
    assert ours.pop("version").split(".")[:2] == kernel.pop("version").split(".")[:2]
    assert ours == kernel


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_notebook_run_by_hand_trains_at_the_smoke_preset(path):
    """Run All in JupyterLab trains for seconds and writes under runs/; only the figures
    notebook, which trains nothing, defaults to the committed quick records."""
    nb = json.loads(path.read_text())
    params = next(c for c in nb["cells"] if "parameters" in c["metadata"].get("tags", []))
    namespace: dict = {}
    exec("".join(params["source"]), namespace)
    assert namespace["preset"] == ("quick" if path.name == "figures.ipynb" else "smoke")
    assert namespace["figures_dir"] is None  # runs/<preset>/figures (kshot_paper.outputs)


def test_every_notebook_the_reproduction_runs_exists():
    jobs = reproduce.plan("smoke", Path("out"), Path("figures_out"))
    assert {j.notebook for j in jobs} == {p.name for p in NOTEBOOKS}


def test_bad_preset_is_rejected_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit):
        reproduce.main(["--preset", "huge", "--out", str(tmp_path)])
    assert "huge" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.fixture(scope="module")
def smoke_reproduction(tmp_path_factory, pytestconfig):
    """Every notebook at the smoke preset (minutes on a loaded 2-core machine); which notebook
    runs is printed as it starts, past pytest's capture."""
    out = tmp_path_factory.mktemp("reproduce")
    figures = out / "figures"
    capman = pytestconfig.pluginmanager.getplugin("capturemanager")
    terminal = _Tee()
    with capman.global_and_fixture_disabled():
        print("\n  smoke reproduction: every notebook through papermill", flush=True)
        with contextlib.redirect_stdout(terminal):
            reproduce.main(["--preset", "smoke", "--out", str(out), "--figures", str(figures)])
    (out / "terminal.txt").write_text(terminal.getvalue())
    return out, figures


class _Tee(io.StringIO):
    """Kept, and passed on to the real stdout."""

    def write(self, text):
        sys.__stdout__.write(text)
        return super().write(text)


def test_the_terminal_shows_each_notebook_and_each_run_of_a_batch(smoke_reproduction):
    """What `make reproduce` prints: every notebook as it starts, then per training notebook
    how many runs it trains and one line per finished run (n of N, its return, time left)."""
    out, _ = smoke_reproduction
    text = (out / "terminal.txt").read_text()
    jobs = reproduce.plan("smoke", out, out / "figures")
    lines = text.splitlines()
    started = [line.split(" -> ")[0] for line in lines if ".ipynb -> " in line]
    assert started == [f"[{i}/{len(jobs)}] {j.notebook}" for i, j in enumerate(jobs, start=1)]
    assert sum(line.startswith("training 6 runs, ") for line in lines) == 4  # nav2d, 3 MuJoCo
    finished = [line for line in lines if line.startswith("[") and "/6] " in line
                and ".ipynb" not in line]
    assert len(finished) == 4 * 6 and all("test return" in line for line in finished)


def test_smoke_reproduction_writes_every_figure_as_a_valid_image(smoke_reproduction):
    out, figures = smoke_reproduction
    for name in EXPECTED_FIGURES:
        png = figures / f"{name}.png"
        assert png.exists(), f"{png} missing"
        with Image.open(png) as im:
            im.verify()
        with Image.open(png) as im:
            assert im.size[0] > 300 and im.size[1] > 200
        assert (figures / f"{name}.pdf").read_bytes().startswith(b"%PDF")
    executed = sorted(p.name for p in (out / "executed").glob("*.ipynb"))
    assert len(executed) == len(reproduce.plan("smoke", out, figures))


def test_executed_notebooks_keep_no_widget_state(smoke_reproduction):
    """Progress bars inside the notebooks are text: a widget's saved state would read 0/N."""
    out, _ = smoke_reproduction
    for path in sorted((out / "executed").glob("*.ipynb")):
        nb = json.loads(path.read_text())
        assert "widgets" not in nb["metadata"], path.name
        mimes = {m for c in nb["cells"] for o in c.get("outputs", []) for m in o.get("data", {})}
        assert not [m for m in mimes if "jupyter.widget" in m], path.name


def test_bias_notebook_conclusion_holds(smoke_reproduction):
    """Estimator (16) within its 95 % interval of (13), estimator (14) outside it."""
    out, _ = smoke_reproduction
    summary = json.loads((out / "bias_summary.json").read_text())
    assert summary["reparam_16_within_ci"] is True
    assert summary["score_14_outside_ci"] is True
    assert abs(summary["mean_16"] - summary["analytic_13"]) <= summary["ci95_16"]


def test_failing_notebook_stops_with_the_cell_error_and_the_executed_copy(tmp_path, capsys):
    job = reproduce.Job("nav2d_bad", "nav2d.ipynb",
                        {"preset": "smoke", "records_dir": str(tmp_path / "r"),
                         "figures_dir": str(tmp_path / "f"), "methods": {"nonsense": 1}})
    with pytest.raises(SystemExit):
        reproduce.run_jobs([job], tmp_path)
    err = capsys.readouterr().err
    assert "ValueError" in err and "nonsense" in err
    assert str(tmp_path / "executed" / "nav2d_bad.ipynb") in err


@pytest.mark.parametrize("preset", ["long", "strong"])
def test_long_reproduction_trains_only_the_mujoco_benchmarks_then_draws(tmp_path, preset):
    """The long and strong presets exist for the MuJoCo benchmarks only: no bias or nav2d
    notebook."""
    jobs = reproduce.plan(preset, tmp_path, tmp_path / "figures")
    assert [j.name for j in jobs] == ["mujoco_cheetah_dir", "mujoco_cheetah_vel",
                                      "mujoco_ant_dir", "figures"]
    assert all(j.parameters["preset"] == preset for j in jobs)


def test_a_successful_batch_prints_no_warning_or_error(tmp_path):
    """The kernels run over Unix sockets (no unencrypted-TCP warning at each start), and
    nothing else in a good run says WARNING or ERROR."""
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "kshot_paper.reproduce", "--preset", "smoke",
                           "--only", "bias_analysis", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    said = [line for line in (proc.stdout + proc.stderr).splitlines()
            if "WARNING" in line or "ERROR" in line or "without encryption" in line]
    assert not said, said
    assert "[1/1] bias_analysis.ipynb" in proc.stdout
