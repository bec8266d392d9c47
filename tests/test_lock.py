"""environment.lock installs anywhere: no local path, every pin exact and hashed, CPU torch.

What can be checked without a network: the lock's own text. Installing it elsewhere needs the
public index plus PyTorch's CPU wheel index (README, Quickstart); here pip's configuration
supplies the sources.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "environment.lock"


def requirements(text: str) -> list[str]:
    """The lock's requirements, one string per entry (continuation lines joined)."""
    joined = re.sub(r"\s*\\\n\s*", " ", text)
    return [line.strip() for line in joined.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def local_paths(text: str) -> list[str]:
    """Absolute paths, file: URLs and home-relative paths anywhere in ``text``."""
    pattern = r"(?:file:\S*|(?<![\w.:/])/(?:[\w.+-]+/)*[\w.+-]+|~/\S*)"
    return re.findall(pattern, text)


def test_local_path_finder_finds_what_it_must():
    sample = "--find-links /srv/wheels\nx==1 --hash=sha256:ab\n--extra-index-url file:///srv/i\n"
    assert local_paths(sample) == ["/srv/wheels", "file:///srv/i"]
    assert local_paths("numpy==2.1.0 \\\n    --hash=sha256:0123abcd\n    # via -r req.in\n") == []


def test_lock_names_no_local_path_and_no_option_lines():
    text = LOCK.read_text()
    assert local_paths(text) == []
    options = [r for r in requirements(text) if r.startswith("-")]
    assert options == [], "sources are pip's configuration, not the lock's"


@pytest.mark.parametrize("path", ["Makefile", "requirements.in", "README.md",
                                  "docs/implementation.md"])
def test_build_files_name_no_local_path(path):
    text = (ROOT / path).read_text()
    found = [p for p in local_paths(text) if p.startswith(("file:", "/opt", "/tmp", "/work",
                                                           "/root", "/home", "~"))]
    assert found == []


def test_every_pin_is_exact_and_hashed():
    reqs = requirements(LOCK.read_text())
    assert len(reqs) > 100
    for req in reqs:
        pin = r"[A-Za-z0-9._-]+(?:\[[\w,-]+\])?==\S+"
        assert re.fullmatch(pin + r"(?: --hash=sha256:[0-9a-f]{64})+", req), \
            f"not an exact, hashed pin: {req[:120]}"


def test_torch_is_the_cpu_build_and_no_cuda_package_is_pulled():
    reqs = requirements(LOCK.read_text())
    names = {r.split("==")[0].lower(): r.split("==")[1].split()[0] for r in reqs}
    assert names["torch"].endswith("+cpu")
    assert not [n for n in names if n.startswith(("nvidia-", "triton"))]


def test_make_env_says_how_to_reach_the_cpu_torch_before_downloading_anything(tmp_path):
    """Without a source of the CPU torch wheel, `make env` stops at once with the fix (before,
    pip gave "No matching distribution" after 48 s of downloads); with pip's configuration
    here, the check passes."""
    import os
    import subprocess

    root = Path(__file__).resolve().parents[1]
    ok = subprocess.run(["make", "-s", "torch-source"], cwd=root, capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    bare = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    bare.update(PIP_CONFIG_FILE=os.devnull, PIP_NO_INDEX="1")
    out = subprocess.run(["make", "-s", "torch-source"], cwd=root, capture_output=True,
                         text=True, timeout=120, env=bare)
    assert out.returncode != 0
    assert "pip finds no torch==2.13.0+cpu" in out.stdout
    assert "PIP_EXTRA_INDEX_URL" in out.stdout
