"""The environment is the one environment.lock describes, and the code base lints clean."""

import importlib.metadata as md
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def locked_pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "environment.lock").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s\\;]+)", line)
        if m:
            pins[m.group(1).lower().replace("_", "-")] = m.group(2)
    return pins


def test_package_imports_and_registers_benchmarks():
    import gymnasium

    import kshot_paper

    assert kshot_paper.__version__ == md.version("kshot_paper")
    assert "HalfCheetah-v5" in gymnasium.registry


def test_lock_has_no_cuda_packages_and_pins_cpu_torch():
    pins = locked_pins()
    assert not [p for p in pins if p.startswith("nvidia-")]
    assert pins["torch"] == "2.13.0+cpu"
    assert pins["mujoco"] == "4.0.1"
    assert all("--hash=sha256:" in block for block in
               (ROOT / "environment.lock").read_text().split("\n\n") if "==" in block)


@pytest.mark.parametrize("name", ["torch", "mujoco", "gymnasium", "numpy", "sacred", "papermill",
                                  "seaborn", "jupyterlab", "setuptools", "pytest", "ruff"])
def test_installed_versions_are_the_locked_ones(name):
    assert md.version(name) == locked_pins()[name]


def test_every_locked_package_is_installed_at_its_version():
    wrong = {}
    for name, version in locked_pins().items():
        try:
            got = md.version(name)
        except md.PackageNotFoundError:
            got = None
        if got != version:
            wrong[name] = (version, got)
    assert not wrong, f"locked vs installed differ: {wrong}"


def test_torch_is_the_cpu_build():
    import torch

    assert torch.__version__ == "2.13.0+cpu"
    assert torch.version.cuda is None


def test_sacred_imports_with_locked_setuptools():
    import sacred  # noqa: F401  (imports pkg_resources; fails with setuptools>=81)

    assert int(md.version("setuptools").split(".")[0]) < 81


def test_ruff_check_is_clean():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", str(ROOT)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_no_mujoco_log_after_loading_halfcheetah(tmp_path, monkeypatch):
    """MuJoCo would append its settotalmass warning to ./MUJOCO_LOG.TXT; the package stops it."""
    monkeypatch.chdir(tmp_path)
    code = ("import kshot_paper, gymnasium as gym; e = gym.make('HalfCheetah-v5'); e.reset(seed=0);"
            "e.step(e.action_space.sample()); e.close()")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path, capture_output=True)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def _relative_links(path: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # not inside code blocks
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    return [link for link in links if not re.match(r"[a-z]+:", link) and not link.startswith("#")]


@pytest.mark.parametrize("doc", ["README.md", "CHANGELOG.md",
                                 *sorted(p.relative_to(ROOT).as_posix()
                                         for p in (ROOT / "docs").glob("*.md"))])
def test_every_relative_link_of_the_docs_names_a_file_that_exists(doc):
    path = ROOT / doc
    missing = [link for link in _relative_links(path)
               if not (path.parent / link.split("#")[0]).exists()]
    assert missing == [], f"{doc} links to files that do not exist: {missing}"


def test_the_readme_fits_in_12_kib_and_names_the_paper_and_its_citation():
    readme = (ROOT / "README.md").read_bytes()
    assert len(readme) <= 12 * 1024, len(readme)
    first_screen = readme.decode()[:1500]
    assert "https://openreview.net/forum?id=-RQVWPX73VP" in first_screen
    assert "@inproceedings{" in first_screen and "CITATION.cff" in first_screen
    assert (ROOT / "CITATION.cff").read_text().count("https://openreview.net/forum?id=") == 1


def test_make_help_lists_every_documented_target():
    out = subprocess.run(["make", "-s", "help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30, check=True).stdout
    documented = re.findall(r"^## .*\n(?:[A-Z_]+ [?:]?=.*\n)*([a-z][a-z-]*):",
                            (ROOT / "Makefile").read_text(), flags=re.M)
    assert {"help", "env", "test", "reproduce", "figures", "lab", "bench", "device-wheels",
            "lock"} <= set(documented)
    for target in documented:
        assert re.search(rf"^  make {target} +\S", out, flags=re.M), target


def test_make_lab_opens_the_notebooks_folder_and_make_figures_names_the_committed_one():
    def dry(target):
        return subprocess.run(["make", "-n", "-o", ".venv/.installed-from-lock", target],
                              cwd=ROOT, capture_output=True, text=True, timeout=30,
                              check=True).stdout

    assert "jupyter lab --notebook-dir=notebooks" in dry("lab")
    assert "--figures figures" in dry("figures")
    assert "--figures" not in dry("reproduce")  # runs/<preset>/figures unless FIGURES= says
