"""What is committed under results/ reads the same on a fresh clone: no machine's paths, wakes by their names,
no scripts (they live in benchmarks/ and recipes/), and a catalogue that names every folder."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: an absolute path of some machine: a checkout, a home, a temporary folder, a Windows drive
MACHINE_PATH = re.compile(r"(?<![\w.~])(?:/work/|/root/|/home/|/tmp/|/Users/|/private/var/|[A-Z]:\\\\)")
#: system paths the docs name on purpose (where torch's and Ray's own files go), not a machine's checkout
DOCS_ALLOWED = ("/tmp/torchinductor_$USER", "/tmp/ray/session_latest/")
BINARY = (".png", ".npz", ".gz", ".pt", ".h5")


def _tracked(*paths: str) -> list[Path]:
    """The files git tracks under `paths` (every file there when this is not a git checkout)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", *paths], cwd=ROOT, capture_output=True, check=True)
        files = [ROOT / f for f in out.stdout.decode().split("\0") if f]
    except (OSError, subprocess.CalledProcessError):
        files = []
    if not files:  # an unpacked archive: what is there
        files = [p for path in paths for p in ([ROOT / path] if (ROOT / path).is_file()
                                               else (ROOT / path).rglob("*")) if p.is_file()]
    return [f for f in files if f.exists()]  # a file deleted in the working tree is not committed any more


def _machine_paths(text: str, allowed: tuple[str, ...] = ()) -> list[str]:
    hits = []
    for m in MACHINE_PATH.finditer(text):
        line = text[text.rfind("\n", 0, m.start()) + 1:text.find("\n", m.end()) % (len(text) + 1)]
        if not any(a in line for a in allowed):
            hits.append(line.strip()[:160])
    return hits


def test_the_pattern_catches_machine_paths_and_spares_the_rest():
    assert _machine_paths('"flow": "/work/wt29/runs/wakes/domain-16_22_16/re100_d32.h5"')
    assert _machine_paths("resuming from /root/.cache/x.ckpt") and _machine_paths("C:\\\\Users\\\\me\\\\w.h5")
    assert _machine_paths("wrote /tmp/tmp.QnEqVbATFM/velocity_seed0/") and _machine_paths("/home/me/navrl")
    assert not _machine_paths("12 D/U∞ and results/study_published/policies/velocity_seed0.pt, km/h, ./tmp/x")
    assert not _machine_paths("(`/tmp/torchinductor_$USER`) holds it", DOCS_ALLOWED)


def test_no_committed_result_holds_a_machine_path():
    bad = {}
    for f in _tracked("results"):
        if f.suffix in BINARY:
            continue
        if hits := _machine_paths(f.read_text(encoding="utf-8", errors="replace")):
            bad[str(f.relative_to(ROOT))] = hits[:3]
    assert not bad, f"machine paths in committed results (name wakes by name, files relative to the root): {bad}"


def test_no_doc_holds_a_machine_path():
    bad = {}
    for f in _tracked("docs", "README.md"):
        if f.suffix in BINARY:
            continue
        if hits := _machine_paths(f.read_text(encoding="utf-8", errors="replace"), DOCS_ALLOWED):
            bad[str(f.relative_to(ROOT))] = hits[:3]
    assert not bad, f"machine paths in the docs: {bad}"


def _strings(obj, where: str = ""):
    if isinstance(obj, str):
        yield where, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _strings(v, f"{where}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from _strings(v, f"{where}[{i}]")


def test_committed_policies_name_their_flows_and_hold_no_path():
    """Every string in every committed policy file is free of machine paths, and a policy's flow is a name a fresh
    clone builds: `cylinder_re400`, `double_gyre`, or a generated wake's canonical name (members joined by
    commas)."""
    import torch

    from envs.flow.wakes import WakeSpec
    from envs.navigation.flows import FLOWS

    policies = [f for f in _tracked("results") if f.suffix == ".pt"]
    assert len(policies) > 100  # the studies' and ablations' policies
    bad, unnamed = {}, {}
    for f in policies:
        obj = torch.load(f, map_location="cpu", weights_only=True)
        hits = [f"{w}={s}" for w, s in _strings({k: v for k, v in obj.items() if k != "net"}) if _machine_paths(s)]
        if hits:
            bad[str(f.relative_to(ROOT))] = hits
        flow = obj.get("policy", obj).get("task", {}).get("flow")
        for member in [] if flow is None else flow.split(","):
            spec = WakeSpec.parse(member)
            if member not in FLOWS and (spec is None or spec.name != member):
                unnamed[str(f.relative_to(ROOT))] = flow
    assert not bad and not unnamed, (bad, unnamed)


def test_results_hold_records_and_the_catalogue_names_every_folder():
    files = _tracked("results")
    scripts = [str(f.relative_to(ROOT)) for f in files if f.suffix in (".py", ".sh")]
    assert not scripts, f"scripts belong in benchmarks/ or recipes/, not results/: {scripts}"
    catalogue = (ROOT / "results" / "README.md").read_text()
    parts = [f.relative_to(ROOT / "results").parts for f in files]
    folders = {p[0] for p in parts if len(p) > 1} | {f"benchmarks/{p[1]}" for p in parts
                                                      if len(p) > 2 and p[0] == "benchmarks"}
    missing = sorted(d for d in folders if f"`{d}/`" not in catalogue)
    assert not missing, f"results/README.md does not list {missing}"
    assert not re.search(r"\d{4}-\d{2}-\d{2}", " ".join(folders)), "a record folder is named by what it measures"


@pytest.mark.parametrize("script", ["recipes/required_rates.py"])
def test_a_moved_script_still_reads_its_records(script):
    """The scripts moved out of results/ run from the root against the committed records they read."""
    import sys

    done = subprocess.run([sys.executable, script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    committed = (ROOT / "results" / "benchmarks" / "wall_clock_targets" / "required_rates.log").read_text()
    assert done.stdout == committed
